"""Miniature KITTI datasets in the real on-disk formats, built by the tests themselves.

- `make_kitti_raw`: a date folder with `calib_cam_to_cam.txt` (the 2011_09_26 values, scaled to
  the miniature image size), optionally `calib_velo_to_cam.txt` and velodyne `.bin` scans, and
  drives `DATE_drive_XXXX_sync/image_02/data/NNNNNNNNNN.png` (and image_03).
- `make_kitti_odometry`: `sequences/NN/image_2/NNNNNN.png`, `sequences/NN/calib.txt`, `poses/NN.txt`.

Frames are a fixed random texture shifted a few pixels per frame, so consecutive frames differ
as a moving camera's would. Import with `from kitti_fixtures import ...` from a test in tests/data
(pytest puts a test's folder on sys.path), or add tests/data to sys.path elsewhere.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

# Full-size KITTI rectified images of 2011_09_26 are 1242x375; these are that date's values.
FULL_WIDTH = 1242
P_RECT_FULL = {
    0: [721.5377, 0.0, 609.5593, 0.0, 0.0, 721.5377, 172.854, 0.0, 0.0, 0.0, 1.0, 0.0],
    1: [721.5377, 0.0, 609.5593, -387.5744, 0.0, 721.5377, 172.854, 0.0, 0.0, 0.0, 1.0, 0.0],
    2: [721.5377, 0.0, 609.5593, 44.85728, 0.0, 721.5377, 172.854, 0.2163791, 0.0, 0.0, 1.0, 0.002745884],
    3: [721.5377, 0.0, 609.5593, -339.5242, 0.0, 721.5377, 172.854, 2.199936, 0.0, 0.0, 1.0, 0.002729905],
}
VELO_R = [7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04, -9.998902e-01,
          9.998621e-01, 7.523790e-03, 1.480755e-02]
VELO_T = [-4.069766e-03, -7.631618e-02, -2.717806e-01]


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth random RGB texture `(height, width, 3)` uint8, wider than any frame cut from it."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(max(2, height // 4), max(2, width // 4), 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((width, height), Image.Resampling.BILINEAR))


def moving_frame(base: np.ndarray, index: int, height: int, width: int, step: int = 3) -> np.ndarray:
    """Frame `index` of a camera panning `step` pixels per frame across `base`."""
    left = (index * step) % (base.shape[1] - width)
    return np.ascontiguousarray(base[:height, left : left + width])


def _line(key: str, values: Iterable[float]) -> str:
    return f"{key}: " + " ".join(f"{v:.6e}" for v in values) + "\n"


def scaled_projection(camera: int, width: int) -> np.ndarray:
    """`P_rect_0X` of the 2011_09_26 calibration, with fx, fy, cx, cy scaled by `width / 1242`.

    Rounded to the 7 significant digits the calibration files hold, so it equals what is read back.
    """
    P = np.array(P_RECT_FULL[camera], dtype=np.float64).reshape(3, 4)
    s = width / FULL_WIDTH
    P[0, 0] *= s
    P[1, 1] *= s
    P[0, 2] *= s
    P[1, 2] *= s
    P[0, 3] *= s
    return np.array([float(f"{v:.6e}") for v in P.reshape(-1)]).reshape(3, 4)


def write_calib_cam_to_cam(path: Path, height: int, width: int) -> dict[int, np.ndarray]:
    """A `calib_cam_to_cam.txt` in the raw data's format; returns `{camera: P_rect (3x4)}`."""
    lines = ["calib_time: 09-Jan-2012 13:57:47\n", _line("corner_dist", [9.95e-02])]
    projections = {}
    for camera in range(4):
        P = scaled_projection(camera, width)
        projections[camera] = P
        c = f"{camera:02d}"
        lines += [
            _line(f"S_{c}", [1392.0, 512.0]),
            _line(f"K_{c}", [P[0, 0], 0, P[0, 2], 0, P[1, 1], P[1, 2], 0, 0, 1]),
            _line(f"D_{c}", [-0.37, 0.2, 2.2e-03, 1.4e-03, -7.2e-02]),
            _line(f"R_{c}", np.eye(3).reshape(-1)),
            _line(f"T_{c}", [0.0, 0.0, 0.0]),
            _line(f"S_rect_{c}", [float(width), float(height)]),
            _line(f"R_rect_{c}", np.eye(3).reshape(-1)),
            _line(f"P_rect_{c}", P.reshape(-1)),
        ]
    path.write_text("".join(lines))
    return projections


def write_calib_velo_to_cam(path: Path) -> np.ndarray:
    """A `calib_velo_to_cam.txt`; returns `T_cam0_velo` (4x4)."""
    path.write_text(
        "calib_time: 15-Mar-2012 11:37:16\n" + _line("R", VELO_R) + _line("T", VELO_T)
        + _line("delta_f", [0.0, 0.0]) + _line("delta_c", [0.0, 0.0])
    )
    T = np.eye(4)
    T[:3, :3] = np.array(VELO_R).reshape(3, 3)
    T[:3, 3] = VELO_T
    return T


@dataclass
class KittiRawFixture:
    root: Path
    date: str
    drives: dict[str, list[int]]
    """Drive number (`"0001"`) -> its frame numbers."""
    height: int
    width: int
    projections: dict[int, np.ndarray] = field(default_factory=dict)
    velo_to_cam: np.ndarray | None = None

    def drive_dir(self, drive: str) -> Path:
        return self.root / self.date / f"{self.date}_drive_{drive}_sync"

    def image_path(self, drive: str, camera: int, frame: int) -> Path:
        return self.drive_dir(drive) / f"image_{camera:02d}" / "data" / f"{frame:010d}.png"

    def velodyne_path(self, drive: str, frame: int) -> Path:
        return self.drive_dir(drive) / "velodyne_points" / "data" / f"{frame:010d}.bin"


def make_kitti_raw(
    root: Path,
    date: str = "2011_09_26",
    drives: Mapping[str, Iterable[int]] | None = None,
    height: int = 24,
    width: int = 80,
    cameras: Iterable[int] = (2, 3),
    velodyne: bool = False,
    points_per_scan: int = 500,
    calib: bool = True,
) -> KittiRawFixture:
    """Write a miniature KITTI raw date folder under `root`.

    Args:
        drives: drive number -> frame numbers (default: drive 0001 with frames 0..5).
        velodyne: also write `calib_velo_to_cam.txt` and one float32 `(N, 4)` scan per frame.
        calib: write `calib_cam_to_cam.txt` (False tests the missing-calibration error).
    """
    root = Path(root)
    drives = {"0001": range(6)} if drives is None else drives
    date_dir = root / date
    date_dir.mkdir(parents=True, exist_ok=True)
    fixture = KittiRawFixture(root, date, {d: list(f) for d, f in drives.items()}, height, width)
    if calib:
        fixture.projections = write_calib_cam_to_cam(date_dir / "calib_cam_to_cam.txt", height, width)
    if velodyne:
        fixture.velo_to_cam = write_calib_velo_to_cam(date_dir / "calib_velo_to_cam.txt")
    rng = np.random.default_rng(0)
    for number, (drive, frames) in enumerate(fixture.drives.items()):
        for camera in cameras:
            base = texture(height, width * 4, seed=10 * number + camera)
            for frame in frames:
                path = fixture.image_path(drive, camera, frame)
                path.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(moving_frame(base, frame, height, width)).save(path)
        if velodyne:
            for frame in frames:
                path = fixture.velodyne_path(drive, frame)
                path.parent.mkdir(parents=True, exist_ok=True)
                # Velodyne frame: x forward, y left, z up; points 5-40 m ahead.
                xyz = np.stack([rng.uniform(5, 40, points_per_scan), rng.uniform(-10, 10, points_per_scan),
                                rng.uniform(-1.5, 1.0, points_per_scan)], axis=1)
                scan = np.concatenate([xyz, rng.uniform(0, 1, (points_per_scan, 1))], axis=1)
                scan.astype(np.float32).tofile(path)
    return fixture


@dataclass
class KittiOdometryFixture:
    root: Path
    sequences: dict[str, int]
    """Sequence name -> number of frames."""
    height: int
    width: int
    P2: np.ndarray


def make_kitti_odometry(root: Path, sequences: Mapping[str, int] | None = None, height: int = 24,
                        width: int = 80, poses: bool = True) -> KittiOdometryFixture:
    """Write `sequences/NN/{image_2, calib.txt}` and `poses/NN.txt` (forward motion, 1 m a frame)."""
    root = Path(root)
    sequences = {"00": 5} if sequences is None else dict(sequences)
    P = {camera: scaled_projection(camera, width) for camera in range(4)}
    for number, (name, count) in enumerate(sequences.items()):
        folder = root / "sequences" / name
        (folder / "image_2").mkdir(parents=True, exist_ok=True)
        calib = "".join(_line(f"P{c}", P[c].reshape(-1)) for c in range(4))
        calib += _line("Tr", np.concatenate([np.array(VELO_R).reshape(3, 3), np.array(VELO_T)[:, None]], 1).reshape(-1))
        (folder / "calib.txt").write_text(calib)
        base = texture(height, width * 4, seed=100 + number)
        for frame in range(count):
            Image.fromarray(moving_frame(base, frame, height, width)).save(folder / "image_2" / f"{frame:06d}.png")
        if poses:
            (root / "poses").mkdir(exist_ok=True)
            rows = [np.concatenate([np.eye(3), [[0.0], [0.0], [float(i)]]], 1).reshape(-1) for i in range(count)]
            (root / "poses" / f"{name}.txt").write_text("".join(" ".join(f"{v:.6e}" for v in r) + "\n" for r in rows))
    return KittiOdometryFixture(root, sequences, height, width, P[2])
