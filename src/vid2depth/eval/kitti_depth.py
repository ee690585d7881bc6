"""KITTI Eigen-split depth ground truth from the velodyne scans, as the field's code builds it.

The rules follow monodepth's ``evaluation_utils.generate_depth_map`` with ``vel_depth=True``
(the same function SfMLearner's ``kitti_eval`` and monodepth2's ``export_gt_depth`` use), so
numbers are comparable with published tables:

- projection ``P_rect_0c @ R_rect_00 @ [R|T]_velo_to_cam`` of homogeneous velodyne points;
- points with velodyne ``x < 0`` (behind the car) are dropped before projecting;
- the stored depth is the velodyne forward coordinate ``x``, not the camera ``z``;
- pixel coordinates are rounded (numpy's round-half-to-even) and shifted by -1, which the
  reference code does "to get the exact same value as KITTI matlab code";
- where several points land on one pixel the nearest (smallest depth) is kept;
- the image size is ``S_rect_0c`` (width, height).
"""

from __future__ import annotations

from collections import abc
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from vid2depth.data.kitti_calib import read_calib_file

EIGEN_TEST_FILES = "kitti_test_files_eigen.txt"
"""The 697-frame Eigen test list shipped as package data (`vid2depth/resources`)."""


@dataclass(frozen=True)
class KittiFrame:
    """One frame of a KITTI raw drive: ``DATE/DRIVE/image_0CAM/data/FRAME.png``."""

    date: str
    drive: str
    camera: int
    frame: str

    @property
    def name(self) -> str:
        return f"{self.date}/{self.drive}/image_0{self.camera}/data/{self.frame}"

    def image_path(self, root: Path) -> Path:
        base = Path(root) / self.date / self.drive / f"image_0{self.camera}" / "data"
        for suffix in (".png", ".jpg"):
            if (base / f"{self.frame}{suffix}").exists():
                return base / f"{self.frame}{suffix}"
        return base / f"{self.frame}.png"

    def velodyne_path(self, root: Path) -> Path:
        return Path(root) / self.date / self.drive / "velodyne_points" / "data" / f"{self.frame}.bin"

    def calib_dir(self, root: Path) -> Path:
        return Path(root) / self.date


def parse_test_line(line: str, source: str = "test list") -> KittiFrame:
    """Parse one test-list line.

    Two layouts are accepted: SfMLearner's image path
    ``2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png`` (anything after the
    first whitespace ignored), and monodepth2's ``2011_09_26/2011_09_26_drive_0002_sync 69 l``
    (side ``l`` is camera 2, ``r`` camera 3).
    """
    fields = line.split()
    if not fields:
        raise ValueError(f"{source}: empty line")
    parts = fields[0].split("/")
    if len(parts) == 5 and parts[2].startswith("image_0") and parts[3] == "data":
        frame = parts[4].rsplit(".", 1)[0]
        camera = parts[2][len("image_0"):]
        if not camera.isdigit() or not frame.isdigit():
            raise ValueError(f"{source}: cannot parse {line.strip()!r}")
        return KittiFrame(parts[0], parts[1], int(camera), frame)
    if len(parts) == 2 and len(fields) >= 2 and fields[1].isdigit():
        side = fields[2] if len(fields) > 2 else "l"
        if side not in ("l", "r"):
            raise ValueError(f"{source}: side must be 'l' or 'r', got {side!r} in {line.strip()!r}")
        return KittiFrame(parts[0], parts[1], 2 if side == "l" else 3, f"{int(fields[1]):010d}")
    raise ValueError(
        f"{source}: cannot parse {line.strip()!r}; expected DATE/DRIVE/image_02/data/FRAME.png "
        "or 'DATE/DRIVE FRAME [l|r]'"
    )


def read_test_files(path: str | Path | None = None) -> list[KittiFrame]:
    """Read a test list (default: the Eigen list shipped with the package), in its order."""
    if path is None:
        text = resources.files("vid2depth").joinpath("resources", EIGEN_TEST_FILES).read_text()
        source = EIGEN_TEST_FILES
    else:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"test list {path} does not exist")
        text = path.read_text()
        source = str(path)
    frames = [
        parse_test_line(line, f"{source}:{number}")
        for number, line in enumerate(text.splitlines(), start=1)
        if line.strip()
    ]
    if not frames:
        raise ValueError(f"{source}: the test list is empty")
    return frames


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """A velodyne scan as homogeneous points `(N, 4)` float64 (forward, left, up, 1)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"velodyne scan {path} does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"{path}: {raw.size} floats is not a whole number of (x, y, z, reflectance) points")
    points = raw.reshape(-1, 4).astype(np.float64)
    points[:, 3] = 1.0
    return points


def velodyne_to_image(cam2cam: dict[str, np.ndarray], velo2cam: dict[str, np.ndarray], camera: int = 2) -> np.ndarray:
    """The 3x4 projection ``P_rect_0c @ R_rect_00 @ [R|T]_velo_to_cam`` from parsed calibration."""
    try:
        T_cam_velo = np.eye(4)
        T_cam_velo[:3, :3] = np.asarray(velo2cam["R"], dtype=np.float64).reshape(3, 3)
        T_cam_velo[:3, 3] = np.asarray(velo2cam["T"], dtype=np.float64).reshape(3)
        R_rect = np.eye(4)
        R_rect[:3, :3] = np.asarray(cam2cam["R_rect_00"], dtype=np.float64).reshape(3, 3)
        P_rect = np.asarray(cam2cam[f"P_rect_0{camera}"], dtype=np.float64).reshape(3, 4)
    except KeyError as error:
        raise ValueError(f"calibration is missing {error.args[0]!r}") from None
    return P_rect @ R_rect @ T_cam_velo


def image_size(cam2cam: dict[str, np.ndarray], camera: int = 2) -> tuple[int, int]:
    """(height, width) of the rectified image from ``S_rect_0c`` (stored as width, height)."""
    key = f"S_rect_0{camera}"
    if key not in cam2cam:
        raise ValueError(f"calibration is missing {key!r}")
    width, height = np.asarray(cam2cam[key], dtype=np.float64).reshape(2).astype(np.int32)
    return int(height), int(width)


def velodyne_depth_map(points: np.ndarray, P_velo_to_img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Sparse depth `(H, W)` float32 from velodyne points `(N, 4)` (see the module rules); 0 = none."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"velodyne points must have shape (N, 4), got {points.shape}")
    points = points[points[:, 0] >= 0]
    projected = points @ np.asarray(P_velo_to_img, dtype=np.float64).T  # (N, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = projected[:, :2] / projected[:, 2:3]
    depth = points[:, 0]
    # The -1 reproduces KITTI's MATLAB (1-based) indexing, as the reference code does.
    u = np.round(uv[:, 0]) - 1
    v = np.round(uv[:, 1]) - 1
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, depth = u[inside].astype(np.int64), v[inside].astype(np.int64), depth[inside]
    out = np.full(height * width, np.inf)
    np.minimum.at(out, v * width + u, depth)  # the nearest point wins on shared pixels
    out[~np.isfinite(out)] = 0  # no point; depths themselves are >= 0 since x < 0 was dropped
    return out.reshape(height, width).astype(np.float32)


def generate_depth_map(calib_dir: str | Path, velodyne_path: str | Path, camera: int = 2) -> np.ndarray:
    """Ground-truth depth `(H, W)` for one frame from its drive's calibration folder and scan."""
    calib_dir = Path(calib_dir)
    cam2cam = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo2cam = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    try:
        P = velodyne_to_image(cam2cam, velo2cam, camera)
        height, width = image_size(cam2cam, camera)
    except ValueError as error:
        raise ValueError(f"{calib_dir}: {error}") from None
    return velodyne_depth_map(load_velodyne_points(velodyne_path), P, height, width)


class VelodyneGroundTruth(abc.Sequence):
    """Ground-truth depth of each test frame, in list order, generated when read.

    Held all at once, the 697 full-size maps of the Eigen split would take 1.3 GB; evaluation
    reads them one at a time. A missing file raises when its frame is read, naming the file.
    """

    def __init__(self, root: str | Path, frames: Sequence[KittiFrame]) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI raw root {self.root} does not exist")
        self.frames = list(frames)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> np.ndarray:
        frame = self.frames[index]
        return generate_depth_map(frame.calib_dir(self.root), frame.velodyne_path(self.root), frame.camera)
