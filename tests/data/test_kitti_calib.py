import numpy as np
import pytest
from kitti_fixtures import P_RECT_FULL, VELO_R, VELO_T, make_kitti_odometry, make_kitti_raw, scaled_projection

from vid2depth.data.kitti_calib import (
    CalibrationError,
    calib_matrix,
    read_calib_file,
    read_odometry_projection,
    read_rect_projection,
    read_velo_to_cam,
)


def test_reads_real_format_and_skips_calib_time(tmp_path):
    make_kitti_raw(tmp_path, height=375, width=1242, drives={"0001": [0]}, cameras=(), velodyne=True)
    calib = read_calib_file(tmp_path / "2011_09_26" / "calib_cam_to_cam.txt")
    assert "calib_time" not in calib
    assert calib["S_rect_02"].tolist() == [1242.0, 375.0]
    np.testing.assert_allclose(calib["P_rect_02"], P_RECT_FULL[2], rtol=1e-6)
    P = read_rect_projection(tmp_path / "2011_09_26" / "calib_cam_to_cam.txt", 2)
    assert P.shape == (3, 4)
    np.testing.assert_allclose(P[:, :3], [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]], rtol=1e-6)


def test_velo_to_cam_is_rigid_4x4(tmp_path):
    make_kitti_raw(tmp_path, drives={"0001": [0]}, cameras=(), velodyne=True)
    T = read_velo_to_cam(tmp_path / "2011_09_26" / "calib_velo_to_cam.txt")
    np.testing.assert_allclose(T[:3, :3], np.reshape(VELO_R, (3, 3)))
    np.testing.assert_allclose(T[:3, 3], VELO_T)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_odometry_projection(tmp_path):
    make_kitti_odometry(tmp_path, {"00": 1}, width=80)
    P2 = read_odometry_projection(tmp_path / "sequences" / "00" / "calib.txt", 2)
    np.testing.assert_allclose(P2, scaled_projection(2, 80), rtol=1e-6)


def test_missing_file_names_it(tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    with pytest.raises(CalibrationError, match="calib_cam_to_cam.txt: calibration file is missing"):
        read_calib_file(path)
    assert issubclass(CalibrationError, ValueError)


@pytest.mark.parametrize(
    "text, match",
    [
        ("P2 1 2 3\n", r"calib.txt:1: expected 'KEY: values'"),
        ("P2: 1 nan 3\n", r"calib.txt:1: P2 contains a non-finite value"),
        ("calib_time: 09-Jan-2012 13:57:47\n\n", "no numeric calibration entries"),
    ],
)
def test_malformed_files(tmp_path, text, match):
    path = tmp_path / "calib.txt"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        read_calib_file(path)


def test_missing_or_short_entry(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: 1 2 3 4 5 6 7 8 9 10 11 12\nP2: 1 2 3\n")
    calib = read_calib_file(path)
    with pytest.raises(CalibrationError, match=r"entry 'P3' is missing \(found \['P0', 'P2'\]\)"):
        calib_matrix(calib, "P3", (3, 4), path)
    with pytest.raises(CalibrationError, match="entry 'P2' has 3 numbers, expected 12"):
        read_odometry_projection(path, 2)
