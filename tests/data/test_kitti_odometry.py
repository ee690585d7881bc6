import json

import numpy as np
import pytest
from kitti_fixtures import make_kitti_odometry

from vid2depth.cli import main
from vid2depth.data.format import ExampleRef, read_intrinsics, read_split
from vid2depth.data.kitti_calib import CalibrationError
from vid2depth.data.kitti_odometry import (
    HELD_OUT_SEQUENCES,
    TRAIN_SEQUENCES,
    parse_sequences,
    prepare_kitti_odometry,
    read_poses,
)
from vid2depth.data.prepare import PrepareSettings

SETTINGS = PrepareSettings(height=16, width=40, workers=1)


@pytest.fixture
def odometry(tmp_path):
    return make_kitti_odometry(tmp_path / "odometry", {"00": 5, "01": 4, "09": 4}, height=24, width=80)


def test_train_sequences_by_default_and_09_10_held_out(odometry, tmp_path):
    out = tmp_path / "out"
    result = prepare_kitti_odometry(odometry.root, out, SETTINGS)
    refs = read_split(out, "train") + read_split(out, "val")
    assert sorted({r.folder for r in refs}) == ["odom_00", "odom_01"]
    assert len(refs) == 3 + 2 == result.train + result.val
    assert sorted(r.frame_id for r in refs if r.folder == "odom_00") == ["000001", "000002", "000003"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert {s["input"].split("/")[-2] for s in manifest["skipped"]} == {f"{i:02d}" for i in range(2, 9)}
    assert TRAIN_SEQUENCES == tuple(f"{i:02d}" for i in range(9)) and HELD_OUT_SEQUENCES == ("09", "10")


def test_intrinsics_from_p2(odometry, tmp_path):
    out = tmp_path / "out"
    prepare_kitti_odometry(odometry.root, out, SETTINGS, sequences=("00",))
    P, sx, sy = odometry.P2, 40 / 80, 16 / 24
    expected = [[P[0, 0] * sx, 0, (P[0, 2] + 0.5) * sx - 0.5], [0, P[1, 1] * sy, (P[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(read_intrinsics(ExampleRef("odom_00", "000002").cam_path(out)), expected, rtol=1e-12)


def test_poses_are_read_and_checked(odometry, tmp_path):
    poses = read_poses(odometry.root / "poses" / "00.txt")
    assert poses.shape == (5, 4, 4) and poses[3, 2, 3] == 3.0
    path = odometry.root / "poses" / "01.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:3]) + "\n")
    with pytest.raises(ValueError, match=r"poses/01.txt: 3 poses for 4 frames"):
        prepare_kitti_odometry(odometry.root, tmp_path / "out", SETTINGS)
    path.write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"01.txt:1: expected 12 finite numbers"):
        read_poses(path)


def test_missing_calibration_names_the_file(odometry, tmp_path):
    (odometry.root / "sequences" / "01" / "calib.txt").unlink()
    with pytest.raises(CalibrationError, match=r"sequences/01/calib.txt: calibration file is missing"):
        prepare_kitti_odometry(odometry.root, tmp_path / "out", SETTINGS)


def test_parse_sequences():
    assert parse_sequences("00-03,05") == ("00", "01", "02", "03", "05")
    assert parse_sequences("9,10") == ("09", "10")
    with pytest.raises(ValueError, match="sequences must look like"):
        parse_sequences("abc")


def test_cli_held_out_sequence_on_request(odometry, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["prepare", "kitti-odometry", "--input", str(odometry.root), "--out", str(out), "--sequences", "09",
                 "--height", "16", "--width", "40", "--workers", "1", "--val-fraction", "0"])
    assert code == 0
    assert [r.folder for r in read_split(out, "train")] == ["odom_09", "odom_09"]
    assert "2 examples (2 train, 0 val" in capsys.readouterr().out
