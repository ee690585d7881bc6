import json

import numpy as np
import pytest
from PIL import Image

from eval_cli_checkpoint import HEIGHT, WIDTH, write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import main
from vid2depth.eval.infer import read_video
from vid2depth.data.format import read_kitti_poses
from vid2depth.eval.pose import read_tum_trajectory
from vid2depth.eval.visualize import read_ply, write_video


NATIVE_HEIGHT = 40
"""`moving_frames`' 48x80 at the checkpoint's 64 columns: 38.4 rows, rounded to a multiple of 8."""


def moving_frames(n, height=48, width=80):
    """A textured strip sliding sideways: something for both networks to look at."""
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (height, width + 4 * n, 3), dtype=np.uint8)
    return [texture[:, 4 * i : 4 * i + width] for i in range(n)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def test_single_image(tmp_path, checkpoint):
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    out = tmp_path / "out"
    assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--output", str(out),
                 "--ply-frame", "0", "--intrinsics", "50,50,39.5,23.5"]) == 0
    depth = np.load(out / "depth" / "frame_000000.npy")
    assert depth.shape == (NATIVE_HEIGHT, WIDTH) and depth.dtype == np.float32 and np.all(depth > 0)
    assert np.asarray(Image.open(out / "depth" / "frame_000000.png")).shape == (NATIVE_HEIGHT, WIDTH, 3)
    assert not (out / "trajectory_kitti.txt").exists()  # one frame has no ego-motion
    points, colors = read_ply(out / "cloud_frame_000000.ply")
    assert points.shape == (NATIVE_HEIGHT * WIDTH, 3) and colors.shape == points.shape
    # z of each point is the predicted depth of its pixel
    np.testing.assert_allclose(points[:, 2], depth.reshape(-1), rtol=1e-5)


def test_image_folder_trajectory(tmp_path, checkpoint):
    frames = moving_frames(6)
    (tmp_path / "seq").mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(tmp_path / "seq" / f"{i:04d}.jpg")
    out = tmp_path / "out"
    assert main(["infer", str(tmp_path / "seq"), "--checkpoint", str(checkpoint), "--output", str(out),
                 "--fps", "5"]) == 0
    assert sorted(p.name for p in (out / "depth").glob("*.npy")) == [f"frame_{i:06d}.npy" for i in range(6)]
    poses = read_kitti_poses(out / "trajectory_kitti.txt")
    times, tum = read_tum_trajectory(out / "trajectory_tum.txt")
    assert poses.shape == (6, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(times, np.arange(6) / 5)
    np.testing.assert_allclose(tum, poses, atol=1e-6)
    assert (out / "trajectory.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 6


def test_video(tmp_path, checkpoint):
    write_video(tmp_path / "clip.mp4", moving_frames(5), fps=10)
    out = tmp_path / "out"
    assert main(["infer", str(tmp_path / "clip.mp4"), "--checkpoint", str(checkpoint), "--output", str(out)]) == 0
    assert len(list((out / "depth").glob("frame_*.npy"))) == 5
    video, fps = read_video(out / "depth.mp4")
    assert len(video) == 5 and fps == pytest.approx(10)
    assert video[0].shape == (2 * NATIVE_HEIGHT, WIDTH, 3)  # input above depth
    times, _ = read_tum_trajectory(out / "trajectory_tum.txt")
    np.testing.assert_allclose(times, np.arange(5) / 10)


def test_bad_inputs(tmp_path, checkpoint, capsys):
    args = ["--checkpoint", str(checkpoint), "--output", str(tmp_path / "out")]
    assert main(["infer", str(tmp_path / "missing.png"), *args]) == 2
    assert "missing.png" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("hello")
    assert main(["infer", str(tmp_path / "notes.txt"), *args]) == 2
    assert "unknown input type" in capsys.readouterr().err
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    assert main(["infer", str(tmp_path / "im.png"), *args, "--ply-frame", "3"]) == 2
    assert "out of range" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["infer", str(tmp_path / "empty"), *args]) == 2
    assert "no images" in capsys.readouterr().err


def _sequence(tmp_path, n=6):
    folder = tmp_path / "seq"
    folder.mkdir(exist_ok=True)
    for i, frame in enumerate(moving_frames(n)):
        Image.fromarray(frame).save(folder / f"{i:04d}.png")
    return folder


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_earlier_outputs_are_refused_or_all_replaced(tmp_path, checkpoint, capsys):
    out = tmp_path / "out"
    args = ["--checkpoint", str(checkpoint), "--out", str(out)]
    assert main(["infer", str(_sequence(tmp_path)), *args]) == 0
    capsys.readouterr()
    before = sorted(p.name for p in out.rglob("*"))
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    assert main(["infer", str(tmp_path / "im.png"), *args]) == 2
    line = _one_line(capsys)
    assert "holds an earlier run's outputs" in line and "--overwrite" in line
    assert sorted(p.name for p in out.rglob("*")) == before
    assert main(["infer", str(tmp_path / "im.png"), *args, "--overwrite"]) == 0
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["frame_000000.npy", "frame_000000.png"]
    assert not (out / "trajectory_kitti.txt").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sources"] == {"frame_000000": str(tmp_path / "im.png")}


def test_resizing_is_reported(tmp_path, checkpoint, capsys):
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    args = ["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--overwrite",
            "--out", str(tmp_path / "o")]
    assert main(args) == 0
    assert (f"input frames of 80x48 were resized to {WIDTH}x{NATIVE_HEIGHT}, their own aspect at the training's "
            f"pixel scale (set by the width); outputs are at {WIDTH}x{NATIVE_HEIGHT} (--shape native)"
            in capsys.readouterr().out)
    assert main([*args, "--shape", "crops"]) == 0
    assert (f"input frames of 80x48 were cut into 3 crops at the network's {WIDTH}x{HEIGHT}, their depths merged; "
            f"outputs are at {WIDTH}x{NATIVE_HEIGHT} (--shape crops)" in capsys.readouterr().out)
    assert main([*args, "--shape", "squash"]) == 0
    assert (f"input frames of 80x48 were resized to the network's {WIDTH}x{HEIGHT}; outputs are at {WIDTH}x{HEIGHT} "
            "(--shape squash)" in capsys.readouterr().out)
    # Frames at the training size are not resized, and nothing says so.
    Image.fromarray(moving_frames(1, HEIGHT, WIDTH)[0]).save(tmp_path / "small.png")
    assert main(["infer", str(tmp_path / "small.png"), "--checkpoint", str(checkpoint),
                 "--out", str(tmp_path / "s")]) == 0
    assert "resized" not in capsys.readouterr().out


def test_shape_flag(tmp_path, checkpoint, capsys):
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    sizes = {}
    for name, flags in (("default", []), ("native", ["--shape", "native"]), ("crops", ["--shape", "crops"]),
                        ("squash", ["--shape", "squash"]), ("alias", ["--squash"])):
        out = tmp_path / name
        assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--out", str(out),
                     *flags]) == 0
        summary = json.loads((out / "summary.json").read_text())
        sizes[name] = (summary["shape"], np.load(out / "depth" / "frame_000000.npy").shape)
        assert summary["output_size"] == list(sizes[name][1]) and summary["model_size"] == [HEIGHT, WIDTH]
    assert sizes == {"default": ("native", (NATIVE_HEIGHT, WIDTH)), "native": ("native", (NATIVE_HEIGHT, WIDTH)),
                     "crops": ("crops", (NATIVE_HEIGHT, WIDTH)), "squash": ("squash", (HEIGHT, WIDTH)),
                     "alias": ("squash", (HEIGHT, WIDTH))}
    np.testing.assert_array_equal(np.load(tmp_path / "alias" / "depth" / "frame_000000.npy"),
                                  np.load(tmp_path / "squash" / "depth" / "frame_000000.npy"))
    capsys.readouterr()
    assert _exit_code(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--out",
                       str(tmp_path / "bad"), "--shape", "stretch"]) == 2
    assert "--shape" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_frames_of_the_training_aspect_are_inferred_as_before(tmp_path, checkpoint):
    # 64x128 frames for the 32x64 checkpoint: native is the training size, and every file is
    # byte for byte what --squash (the behaviour before --shape) writes.
    write_video(tmp_path / "clip.mp4", moving_frames(4, 2 * HEIGHT, 2 * WIDTH), fps=10)
    files = {}
    for name, flags in (("native", []), ("squash", ["--squash"])):
        out = tmp_path / name
        assert main(["infer", str(tmp_path / "clip.mp4"), "--checkpoint", str(checkpoint), "--out", str(out),
                     "--ply-frame", "2", *flags]) == 0
        assert json.loads((out / "summary.json").read_text())["output_size"] == [HEIGHT, WIDTH]
        files[name] = {p.relative_to(out): p.read_bytes() for p in out.rglob("*")
                       if p.is_file() and p.name != "summary.json"}
    assert len(files["native"]) == 13 and files["native"] == files["squash"]


def _exit_code(argv) -> int:
    """main's exit code, also where argparse rejects a value (it exits with 2)."""
    try:
        return main(argv)
    except SystemExit as stop:
        return stop.code


@pytest.mark.parametrize("flags", [["--intrinsics", "nan,50,39.5,23.5"], ["--intrinsics", "50,50,39.5"],
                                   ["--hfov", "0"], ["--fps", "-1"]])
def test_bad_camera_and_rate_fail_before_writing(tmp_path, checkpoint, flags):
    out = tmp_path / "out"
    assert _exit_code(["infer", str(_sequence(tmp_path)), "--checkpoint", str(checkpoint), "--out", str(out),
                       "--ply-frame", "0", *flags]) == 2
    assert not out.exists()


def test_point_clouds_use_the_training_intrinsics(tmp_path, capsys):
    K = [[40.0, 0.0, 30.0], [0.0, 36.0, 14.0], [0.0, 0.0, 1.0]]
    with_K = write_tiny_checkpoint(tmp_path / "k.pt", train_intrinsics=K)
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    out = tmp_path / "out"
    # At the native 40x64 the training frame is taken for the middle 32 rows: cy 4 rows lower.
    # Squashed to the model size: as stored.
    for flags, height, cy in (([], NATIVE_HEIGHT, 18.0), (["--squash"], HEIGHT, 14.0)):
        assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(with_K), "--out", str(out),
                     "--ply-frame", "0", "--overwrite", *flags]) == 0
        assert "note" not in capsys.readouterr().err
        points, _ = read_ply(out / "cloud_frame_000000.ply")
        depth = np.load(out / "depth" / "frame_000000.npy").reshape(-1)
        u = np.tile(np.arange(WIDTH), height)
        v = np.repeat(np.arange(height), WIDTH)
        np.testing.assert_allclose(points[:, 0], (u - 30.0) * depth / 40.0, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(points[:, 1], (v - cy) * depth / 36.0, rtol=1e-4, atol=1e-5)
    # The input's camera with the training's sets the native scale: fx 100 against 40, 0.4 -> 16x32.
    assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(with_K), "--out", str(out), "--overwrite",
                 "--intrinsics", "100,100,39.5,23.5"]) == 0
    assert "resized to 32x16, their own aspect at the training's pixel scale (set by the focal length)" in (
        capsys.readouterr().out)
    assert np.load(out / "depth" / "frame_000000.npy").shape == (16, 32)
    # An older checkpoint without them: today's field of view, said in one line.
    old = write_tiny_checkpoint(tmp_path / "old.pt")
    assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(old), "--out", str(tmp_path / "o2"),
                 "--ply-frame", "0"]) == 0
    err = capsys.readouterr().err
    assert "stores no training intrinsics" in err and "50.9 degree" in err


def test_truncated_checkpoint_and_unwritable_output_are_one_line(tmp_path, checkpoint, capsys):
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(checkpoint.read_bytes()[:1000])
    assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(cut), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert f"{cut}: not a readable checkpoint: truncated or not a checkpoint" in line
    assert "PytorchStreamReader" not in line and "zip" not in line
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--out", str(blocker / "o")]) == 2
    assert f"{blocker / 'o'}: --out cannot be made" in _one_line(capsys)


def test_every_video_type_that_prepare_reads_is_inferred(tmp_path, checkpoint, capsys):
    """One list of video suffixes serves prepare and infer: .m4v was prepare's only."""
    write_video(tmp_path / "clip.m4v", moving_frames(3), fps=10)
    out = tmp_path / "out"
    assert main(["infer", str(tmp_path / "clip.m4v"), "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    assert sorted(p.name for p in (out / "depth").glob("*.npy")) == [f"frame_{i:06d}.npy" for i in range(3)]
    assert (out / "depth.mp4").is_file()


def test_precision(tmp_path, checkpoint, capsys):
    Image.fromarray(moving_frames(1)[0]).save(tmp_path / "im.png")
    depths = {}
    for name in ("fp32", "bf16"):
        out = tmp_path / name
        assert main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--out", str(out),
                     "--precision", name]) == 0
        depths[name] = np.load(out / "depth" / "frame_000000.npy")
        assert depths[name].dtype == np.float32
    # bf16 ran (the depths differ) and stays close to fp32.
    assert not np.array_equal(depths["bf16"], depths["fp32"])
    assert np.median(np.abs(depths["bf16"] - depths["fp32"]) / depths["fp32"]) < 0.02
    with pytest.raises(SystemExit) as exit_info:
        main(["infer", str(tmp_path / "im.png"), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "x"),
              "--precision", "fp16"])
    assert exit_info.value.code == 2 and "--precision" in capsys.readouterr().err
