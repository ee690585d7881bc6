"""`vid2depth fit` end to end on short synthetic 16:9 videos with ground truth (issue #37).

Each test runs the real command line on a video that `vid2depth synth --video` rendered, with no
flag but the step count, and reads every output back: depth per frame, depth.mp4, the
trajectories, the fused cloud, the intrinsics and the report.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vid2depth.cli import main
from vid2depth.data.format import read_kitti_poses
from vid2depth.data.synthetic.dataset import load_sequence
from vid2depth.eval.fuse import fuse_point_cloud, scale_aligned_distance
from vid2depth.eval.infer import read_video
from vid2depth.eval.visualize import read_ply
from vid2depth.fit import score_depth

SCENE = "train_000"
# The drive's 400-step fit takes about 10 minutes at one thread beside another job on 2 cores of an
# AMD EPYC Zen 3 (2026-12-25; the 600 steps before took 15 min 24 s beside `make test`'s other
# worker); on a container 2.6x slower it would run past the suite's 600-s limit: this module's
# limit is 30 minutes (still a guard against a hang). It is the suite's longest module, so
# tests/conftest.py collects it first.
pytestmark = pytest.mark.timeout(1800)


def _video(tmp_path_factory, motion: str, frames: int) -> Path:
    root = tmp_path_factory.mktemp(motion)
    assert main(["synth", "--out", str(root), "--motion", motion, "--scenes", "1", "--val-scenes", "1",
                 "--test-scenes", "1", "--frames", str(frames), "--height", "72", "--width", "128",
                 "--video", "--overwrite"]) == 0
    return root / "sequences" / SCENE


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 16:9 drive (81 degrees, 1 m a frame) and its fit: 400 steps, the camera learned."""
    scene = _video(tmp_path_factory, "drive", 60)
    out = tmp_path_factory.mktemp("fit_drive") / "fit"
    assert main(["fit", str(scene / "video.mp4"), "--out", str(out), "--steps", "400"]) == 0
    return scene, out


def test_a_drive_gets_the_vehicle_recipe_and_every_output(drive):
    scene, out = drive
    record = json.loads((out / "fit.json").read_text())
    choices = record["choices"]
    assert choices["recipe"] == "vehicle" and choices["learn_intrinsics"]
    assert "mount_deg" not in record["outputs"]  # with a learned camera a fit learns no mount
    assert (choices["height"], choices["width"], choices["crops"]) == (72, 128, "none")
    assert record["training"]["steps"] == 400
    summary = record["outputs"]["inputs"]["video"]
    assert summary["frames"] == 60 and summary["output_size"] == [72, 128] and summary["shape"] == "native"
    depths = sorted((out / "video" / "depth").glob("frame_*.npy"))
    assert len(depths) == 60 and np.load(depths[0]).shape == (72, 128)
    assert len(list((out / "video" / "depth").glob("frame_*.png"))) == 60
    frames, _ = read_video(out / "video" / "depth.mp4")
    assert len(frames) == 60 and frames[0].shape[:2] == (144, 128)  # input above depth
    stride = choices["strides"]["video"]
    poses = read_kitti_poses(out / "video" / "trajectory_kitti.txt")
    assert len(poses) == len(range(0, 60, stride)) == len(summary["trajectory_frames"])
    tum = np.loadtxt(out / "video" / "trajectory_tum.txt")
    fps = load_sequence(scene).fps
    assert np.allclose(tum[:, 0], np.arange(0, 60, stride) / fps)
    points, colours = read_ply(out / "video" / "cloud.ply")
    assert len(points) > 1000 and colours is not None and np.isfinite(points).all()
    K = np.loadtxt(out / "intrinsics.txt")
    assert K.shape == (3, 3) and K[0, 0] > 0 and K[2, 2] == 1
    html = (out / "report.html").read_text()
    for picture in ("training.png", "video_depth.png", "video_trajectory.png", "video_cloud.png"):
        assert f"report/{picture}" in html and (out / "report" / picture).stat().st_size > 1000
    assert "vehicle" in html
    assert any("focal length" in w for w in record["warnings"]) and "focal length" in html


def test_a_drive_fit_learns_depth_and_a_cloud_near_the_truth(drive):
    scene, out = drive
    truth = load_sequence(scene)
    scores = score_depth(out / "video" / "depth", list(truth.depths))
    # Abs Rel over the constant map's (0.752), measured on an AMD EPYC Zen 3 (fp32, one thread)
    # with --seed 0/1/2/3/4/5 at 400 steps and the recipe's loss weights of 2026-12-25:
    # 0.347/0.604/0.532/0.622/0.353/0.750 (at 600 steps, seeds 0/1/2: 0.311/0.568/0.530). Another
    # CPU's rounding makes another run, so the bound is 20 % above the worst seed; a network that
    # learned nothing, or collapsed to a constant, scores about 1.0. docs/findings.md ("Your own
    # video") has the other sizes and step counts tried.
    assert scores["abs_rel"] < 0.9 * scores["constant_abs_rel"], scores
    record = json.loads((out / "fit.json").read_text())
    stride = record["choices"]["strides"]["video"]
    keyframes = np.arange(0, len(truth.frames), stride)
    trajectory = np.linalg.inv(truth.poses[0])[None] @ truth.poses[keyframes]
    reference, _ = fuse_point_cloud(truth.depths[keyframes], truth.frames[keyframes], truth.K, trajectory)
    points, _ = read_ply(out / "video" / "cloud.ply")
    points = points[np.random.default_rng(0).choice(len(points), min(len(points), 20000), replace=False)]
    distance = scale_aligned_distance(points, reference)
    median_depth = float(np.median(truth.depths[truth.depths > 0]))
    # The median distance from the fit's points to the truth's after one global scale. Measured on
    # an AMD EPYC Zen 3 (fp32), seeds 0/1/2/3/4/5 at 400 steps: 0.106/0.114/0.114/0.112/0.122/0.146
    # of the median depth (11.3 m; at 600 steps with the paper's loss weights, seeds 0-4 scored
    # 0.109/0.147/0.121/0.119/0.118). This checks that the cloud lies in the scene's frame (the
    # poses' direction, one scale for depth and motion): a constant-depth sheet moved by the fit's
    # own poses scored 0.139 at seed 0 of 300 steps, so the depth itself is checked by the Abs Rel
    # above, not here.
    assert distance < 0.2 * median_depth, (distance, median_depth)


def test_resume_trains_on_and_infers_again(drive, tmp_path):
    scene, out = drive
    copy = tmp_path / "fit"
    shutil.copytree(out, copy)
    assert main(["fit", str(scene / "video.mp4"), "--out", str(copy), "--resume", "--steps", "405"]) == 0
    record = json.loads((copy / "fit.json").read_text())
    assert record["training"]["steps"] == 405
    assert record["choices"] == json.loads((out / "fit.json").read_text())["choices"]


def test_a_hand_held_ride_gets_the_hand_held_recipe(tmp_path_factory, capsys):
    scene = _video(tmp_path_factory, "bike", 40)
    out = tmp_path_factory.mktemp("fit_bike") / "fit"
    assert main(["fit", str(scene / "video.mp4"), "--out", str(out), "--steps", "3"]) == 0
    printed = capsys.readouterr()
    assert "recipe: hand-held" in printed.err and "recipe hand-held, 3 steps" in printed.out
    record = json.loads((out / "fit.json").read_text())
    assert record["choices"]["recipe"] == "hand-held" and record["choices"]["strides"]["video"] > 1
    assert not any("focal length" in w for w in record["warnings"])
    assert (out / "video" / "cloud.ply").is_file() and (out / "report.html").is_file()


def test_a_learned_mount_is_printed_and_stored(tmp_path_factory, capsys):
    """`--set model.learn_mount=true --set model.mount_axes=both` (a fit that learns the camera
    learns no mount; the vehicle recipe's mount is its vertical angle alone): the direction the
    camera travels in, as the pose network's learned mount says (`mount_angles_deg`), in fit.json
    and on the terminal."""
    from vid2depth.models.pose_net import mount_angles_deg
    from vid2depth.training.checkpoint import load_checkpoint

    scene = _video(tmp_path_factory, "drive", 16)
    out = tmp_path_factory.mktemp("fit_mount") / "fit"
    assert main(["fit", str(scene / "video.mp4"), "--out", str(out), "--steps", "3",
                 "--set", "model.learn_mount=true", "--set", "model.mount_axes=both"]) == 0
    record = json.loads((out / "fit.json").read_text())
    mount = record["outputs"]["mount_deg"]
    state = load_checkpoint(Path(record["outputs"]["checkpoint"]))
    right, down = mount_angles_deg(state["pose_net"]["mount"])
    assert mount == {"right": right, "down": down} and right != 0.0 and down != 0.0  # 3 Adam steps moved both
    assert f"{right:+.1f} deg to the right and {down:+.1f} deg down" in capsys.readouterr().err
