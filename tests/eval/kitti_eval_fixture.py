"""A hand-made miniature KITTI raw drive whose velodyne ground truth is known pixel by pixel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

DATE = "2011_09_26"
DRIVE = "2011_09_26_drive_0002_sync"
HEIGHT, WIDTH = 6, 8

CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_00: 8.000000e+00 6.000000e+00
R_rect_00: 1 0 0 0 1 0 0 0 1
P_rect_00: 10 0 2.5 0 0 10 2.6 0 0 0 1 0
S_rect_02: 8.000000e+00 6.000000e+00
R_rect_02: 1 0 0 0 1 0 0 0 1
P_rect_02: 10 0 2.5 0 0 10 2.6 0 0 0 1 0
"""
# Velodyne (forward, left, up) to camera (right, down, forward), camera 1 m behind the scanner.
VELO_TO_CAM = """calib_time: 15-Mar-2012 11:37:16
R: 0 -1 0 0 0 -1 1 0 0
T: 0 0 1
delta_f: 0 0
delta_c: 0 0
"""

# Each row: velodyne (x, y, z). Camera point = (-y, -z, x + 1); pixel = 10 * (X/Z, Y/Z) + (2.5, 2.6),
# rounded half-to-even, minus 1.
POINTS = np.array(
    [
        [5.0, 0.0, 0.0],   # cam (0, 0, 6): u 2.5 -> 2 -> 1, v 2.6 -> 3 -> 2: pixel (2, 1), depth 5 (x, not z = 6)
        [4.0, 0.0, 0.0],   # same pixel, nearer: kept
        [9.0, -1.0, 0.5],  # cam (1, -0.5, 10): u 3.5 -> 4 -> 3, v 2.1 -> 2 -> 1: pixel (1, 3), depth 9
        [9.0, 1.3, 0.0],   # cam (-1.3, 0, 10): u 1.2 -> 1 -> 0, v 2: pixel (2, 0), depth 9
        [-3.0, 0.0, 0.0],  # behind the scanner: dropped
        [0.0, -2.0, 0.0],  # cam (2, 0, 1): u 22.5: outside the image
    ]
)
EXPECTED = np.zeros((HEIGHT, WIDTH), dtype=np.float32)
EXPECTED[2, 1] = 4.0
EXPECTED[1, 3] = 9.0
EXPECTED[2, 0] = 9.0


def write_kitti_raw(root: Path, frame_ids=("0000000069",), points=POINTS) -> list[str]:
    """Write calibration, one velodyne scan and one image per frame; return the test-list lines."""
    root = Path(root)
    (root / DATE).mkdir(parents=True, exist_ok=True)
    (root / DATE / "calib_cam_to_cam.txt").write_text(CAM_TO_CAM)
    (root / DATE / "calib_velo_to_cam.txt").write_text(VELO_TO_CAM)
    velo_dir = root / DATE / DRIVE / "velodyne_points" / "data"
    image_dir = root / DATE / DRIVE / "image_02" / "data"
    velo_dir.mkdir(parents=True, exist_ok=True)
    image_dir.mkdir(parents=True, exist_ok=True)
    scan = np.concatenate([points, np.full((len(points), 1), 0.5)], axis=1).astype(np.float32)
    rng = np.random.default_rng(0)
    lines = []
    for frame_id in frame_ids:
        scan.tofile(velo_dir / f"{frame_id}.bin")
        image = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
        Image.fromarray(image).save(image_dir / f"{frame_id}.png")
        lines.append(f"{DATE}/{DRIVE}/image_02/data/{frame_id}.png")
    return lines
