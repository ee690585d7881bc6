"""KITTI calibration files: `calib_cam_to_cam.txt`, `calib_velo_to_cam.txt`, odometry `calib.txt`.

All three are text files of `KEY: v1 v2 ...` lines (the raw data's development kit,
`devkit/readme.txt`, and the odometry kit's `readme.txt`). Raw-data files also carry a
`calib_time: 09-Jan-2012 13:57:47` line, which is not numeric and is left out of the result.

- `calib_cam_to_cam.txt`: `S_0X`, `K_0X`, `D_0X`, `R_0X`, `T_0X`, `S_rect_0X`, `R_rect_0X` (9
  numbers, row-major 3x3) and `P_rect_0X` (12 numbers, row-major 3x4) for cameras 00..03, plus
  `corner_dist`.
- `calib_velo_to_cam.txt`: `R` (9) and `T` (3), mapping velodyne points into camera 00,
  plus `delta_f` and `delta_c`.
- odometry `sequences/NN/calib.txt`: `P0`..`P3` (12 numbers each) and `Tr` (12, velodyne to
  camera 0); the keys there have no underscore.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class CalibrationError(ValueError):
    """A calibration file is missing or malformed; the message names the file."""


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """Read every numeric `KEY: v1 v2 ...` line of a KITTI calibration file.

    Returns:
        `{key: float64 vector}`; keys whose values are not all numbers (such as `calib_time`)
        are left out.
    Raises:
        CalibrationError: the file is missing or unreadable, a non-blank line has no `KEY:`
            prefix, a value is not finite, or no numeric entry is found.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file is missing")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise CalibrationError(f"{path}: cannot read calibration file ({error})") from None
    values: dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, colon, rest = line.partition(":")
        if not colon or not key.strip():
            raise CalibrationError(f"{path}:{number}: expected 'KEY: values', got {line.strip()!r}")
        try:
            vector = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # a text entry such as calib_time
        if vector.size == 0:
            continue
        if not np.all(np.isfinite(vector)):
            raise CalibrationError(f"{path}:{number}: {key.strip()} contains a non-finite value")
        values[key.strip()] = vector
    if not values:
        raise CalibrationError(f"{path}: no numeric calibration entries found")
    return values


def calib_matrix(calib: dict[str, np.ndarray], key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """Entry `key` of a calibration read from `path`, reshaped row-major to `shape`."""
    if key not in calib:
        raise CalibrationError(f"{path}: entry {key!r} is missing (found {sorted(calib)})")
    vector = calib[key]
    if vector.size != int(np.prod(shape)):
        raise CalibrationError(f"{path}: entry {key!r} has {vector.size} numbers, expected {int(np.prod(shape))}")
    return vector.reshape(shape)


def read_rect_projection(path: Path, camera: int) -> np.ndarray:
    """`P_rect_0X` (3x4) of camera `X` from a raw-data `calib_cam_to_cam.txt`."""
    return calib_matrix(read_calib_file(path), f"P_rect_{camera:02d}", (3, 4), path)


def read_rect_rotation(path: Path, camera: int = 0) -> np.ndarray:
    """`R_rect_0X` (3x3), the rectifying rotation, from a raw-data `calib_cam_to_cam.txt`."""
    return calib_matrix(read_calib_file(path), f"R_rect_{camera:02d}", (3, 3), path)


def read_velo_to_cam(path: Path) -> np.ndarray:
    """`T_cam0_velo` (4x4) from a raw-data `calib_velo_to_cam.txt` (`R` and `T` entries)."""
    calib = read_calib_file(path)
    T = np.eye(4)
    T[:3, :3] = calib_matrix(calib, "R", (3, 3), path)
    T[:3, 3] = calib_matrix(calib, "T", (3,), path)
    return T


def read_odometry_projection(path: Path, camera: int = 2) -> np.ndarray:
    """`P{camera}` (3x4) from an odometry `sequences/NN/calib.txt`."""
    return calib_matrix(read_calib_file(path), f"P{camera}", (3, 4), path)
