import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from eval_cli_checkpoint import write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import main
from vid2depth.data.format import write_kitti_poses
from vid2depth.eval.pose import chain_trajectory

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
from kitti_eval_fixture import DATE, DRIVE, EXPECTED, write_kitti_raw  # noqa: E402


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture
def kitti(tmp_path):
    lines = write_kitti_raw(tmp_path / "raw", frame_ids=("0000000001", "0000000002", "0000000003"))
    (tmp_path / "list.txt").write_text("\n".join(lines) + "\n")
    return tmp_path


def test_depth_from_predictions(kitti, capsys):
    preds = np.stack([EXPECTED * 2.0 + (EXPECTED == 0)] * 3)  # exact up to scale where ground truth exists
    np.save(kitti / "pred.npy", preds)
    code = main(["evaluate", "depth", "--predictions", str(kitti / "pred.npy"), "--kitti-root", str(kitti / "raw"),
                 "--test-files", str(kitti / "list.txt"), "--json", str(kitti / "r.json")])
    assert code == 0
    out = capsys.readouterr().out
    assert "| Method | Cap | Abs Rel | Sq Rel | RMSE | RMSE log | δ<1.25 | δ<1.25² | δ<1.25³ |" in out
    assert "| vid2depth | 80 m | 0.000 |" in out and "| vid2depth | 50 m |" in out
    results = json.loads((kitti / "r.json").read_text())
    assert results["caps"]["80"]["count"] == 3 and results["caps"]["80"]["a1"] == 1.0


def test_depth_from_disparity_predictions(kitti):
    np.save(kitti / "disp.npy", 1.0 / np.stack([EXPECTED * 2.0 + (EXPECTED == 0)] * 3))
    assert main(["evaluate", "depth", "--predictions", str(kitti / "disp.npy"), "--prediction-kind", "disp",
                 "--kitti-root", str(kitti / "raw"), "--test-files", str(kitti / "list.txt"),
                 "--json", str(kitti / "r.json")]) == 0
    assert json.loads((kitti / "r.json").read_text())["caps"]["80"]["abs_rel"] == pytest.approx(0, abs=1e-6)


def test_depth_from_checkpoint(kitti, checkpoint, capsys):
    code = main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--kitti-root", str(kitti / "raw"),
                 "--test-files", str(kitti / "list.txt"), "--caps", "80"])
    assert code == 0
    out = capsys.readouterr().out
    assert "| vid2depth | 80 m |" in out and "3 images evaluated, 0 excluded" in out


def test_depth_prediction_count_mismatch(kitti, capsys):
    np.save(kitti / "pred.npy", np.ones((2, 4, 4)))
    assert main(["evaluate", "depth", "--predictions", str(kitti / "pred.npy"), "--kitti-root", str(kitti / "raw"),
                 "--test-files", str(kitti / "list.txt")]) == 2
    assert "2 predictions for 3 frames" in capsys.readouterr().err


def test_depth_missing_velodyne(kitti, capsys):
    (kitti / "raw" / DATE / DRIVE / "velodyne_points" / "data" / "0000000002.bin").unlink()
    np.save(kitti / "pred.npy", np.ones((3, 4, 4)))
    assert main(["evaluate", "depth", "--predictions", str(kitti / "pred.npy"), "--kitti-root", str(kitti / "raw"),
                 "--test-files", str(kitti / "list.txt")]) == 2
    err = capsys.readouterr().err
    assert "0000000002.bin" in err and "does not exist" in err and "Traceback" not in err


def write_odometry(root: Path, sequence: str, n: int) -> np.ndarray:
    rng = np.random.default_rng(int(sequence))
    image_dir = root / "sequences" / sequence / "image_2"
    image_dir.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(rng.integers(0, 256, (20, 60, 3), dtype=np.uint8)).save(image_dir / f"{i:06d}.png")
    steps = np.tile([0.0, 0.0, 1.0, 0.0, 0.02, 0.0], (n - 1, 1))
    poses = chain_trajectory(steps)
    (root / "poses").mkdir(exist_ok=True)
    write_kitti_poses(root / "poses" / f"{sequence}.txt", poses)
    (root / "sequences" / sequence / "times.txt").write_text("\n".join(f"{0.1 * i:.6e}" for i in range(n)) + "\n")
    return poses


def test_pose_kitti_odometry(tmp_path, checkpoint, capsys):
    write_odometry(tmp_path, "09", 6)
    write_odometry(tmp_path, "10", 5)
    code = main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(tmp_path),
                 "--json", str(tmp_path / "ate.json")])
    assert code == 0
    out = capsys.readouterr().out
    assert "ATE (SfMLearner; paper Table 2)" in out and "ATE (true RMSE)" in out
    results = json.loads((tmp_path / "ate.json").read_text())
    assert results["09"]["num_snippets"] == 4 and results["10"]["num_snippets"] == 3
    for seq in ("09", "10"):
        sfm, rmse = results[seq]["ate_sfmlearner"]["mean"], results[seq]["ate_rmse"]["mean"]
        assert sfm > 0 and rmse == pytest.approx(sfm * np.sqrt(3), rel=0.5)  # sqrt(S)/L vs sqrt(S/L)


def test_pose_seq_length_must_match_model(tmp_path, checkpoint, capsys):
    write_odometry(tmp_path, "09", 6)
    assert main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(tmp_path),
                 "--sequences", "09", "--seq-length", "5"]) == 2
    assert "does not match the model" in capsys.readouterr().err


def test_pose_image_pose_count_mismatch(tmp_path, checkpoint, capsys):
    write_odometry(tmp_path, "09", 6)
    (tmp_path / "sequences" / "09" / "image_2" / "000005.png").unlink()
    assert main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(tmp_path),
                 "--sequences", "09"]) == 2
    assert "5 images" in capsys.readouterr().err


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from kitti_fixtures import make_kitti_odometry, make_kitti_raw  # noqa: E402


def test_on_shared_kitti_fixtures(tmp_path, checkpoint, capsys):
    """The data package's miniature KITTI (real calibration layout, random scans) runs end to end."""
    raw = make_kitti_raw(tmp_path / "raw", drives={"0002": [0, 1, 2]}, height=24, width=80, velodyne=True)
    lines = [str(raw.image_path("0002", 2, f).relative_to(raw.root)) for f in range(3)]
    (tmp_path / "list.txt").write_text("\n".join(lines) + "\n")
    assert main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--kitti-root", str(raw.root),
                 "--test-files", str(tmp_path / "list.txt"), "--json", str(tmp_path / "d.json")]) == 0
    results = json.loads((tmp_path / "d.json").read_text())
    for cap in ("80", "50"):
        m = results["caps"][cap]
        assert (m["count"], m["excluded"]) == (3, 0)
        assert np.isfinite(m["abs_rel"]) and 0 <= m["a1"] <= m["a2"] <= m["a3"] <= 1
    odo = make_kitti_odometry(tmp_path / "odo", sequences={"09": 5, "10": 4})
    assert main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(odo.root)]) == 0
    assert "| vid2depth | 10 | 2 x 3 |" in capsys.readouterr().out


def test_pose_five_frame_model(tmp_path, capsys):
    checkpoint = write_tiny_checkpoint(tmp_path / "five.pt", num_frames=5)
    write_odometry(tmp_path, "09", 7)
    assert main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(tmp_path),
                 "--sequences", "09", "--seq-length", "5", "--json", str(tmp_path / "ate.json")]) == 0
    results = json.loads((tmp_path / "ate.json").read_text())
    assert (results["09"]["num_snippets"], results["09"]["seq_length"]) == (3, 5)


def test_json_folder_is_created_and_an_unwritable_one_fails_first(tmp_path, checkpoint, capsys):
    write_odometry(tmp_path, "09", 6)
    write_odometry(tmp_path, "10", 5)
    base = ["evaluate", "pose", "--checkpoint", str(checkpoint), "--kitti-odometry", str(tmp_path)]
    # The prepare syntax for sequence lists, and --num-frames as in prepare and train.
    out = tmp_path / "new" / "deeper" / "ate.json"
    assert main([*base, "--sequences", "09-10", "--num-frames", "3", "--json", str(out)]) == 0
    assert set(json.loads(out.read_text())) >= {"09", "10"}
    capsys.readouterr()
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main([*base, "--sequences", "09", "--json", str(blocker / "ate.json")]) == 2
    err = capsys.readouterr()
    assert err.out == ""  # failed before evaluating: no table printed
    lines = err.err.strip().splitlines()
    assert len(lines) == 1 and f"{blocker / 'ate.json'}: --json cannot be made" in lines[0]
