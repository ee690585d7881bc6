"""KITTI odometry sequences for the ego-motion evaluation.

Layout (the benchmark's download): ``ROOT/sequences/SS/image_2/NNNNNN.png`` (the left colour
camera) and ``ROOT/poses/SS.txt`` (ground truth, one 3x4 camera-to-world matrix per frame, for
sequences 00-10). The ground truth is the pose of the
rectified left camera; rectified cameras share their orientation, so the relative motions of
camera 2 equal camera 0's up to its fixed baseline offset, which the evaluation ignores as the
field's code does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from vid2depth.eval.infer import IMAGE_SUFFIXES, read_image, resize_frames
from vid2depth.data.format import read_kitti_poses as read_poses



def load_odometry_sequence(
    root: str | Path, sequence: str, height: int, width: int, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Frames of one sequence resized to the model size, and its ground-truth poses.

    Returns:
        frames `(N, height, width, 3)` uint8 (stored as the training images are) and poses
        `(N, 4, 4)` camera-to-world.
    """
    root = Path(root)
    image_dir = root / "sequences" / sequence / "image_2"
    if not image_dir.is_dir():
        raise FileNotFoundError(f"KITTI odometry images {image_dir} do not exist")
    files = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    poses = read_poses(root / "poses" / f"{sequence}.txt")
    if len(files) != len(poses):
        raise ValueError(f"sequence {sequence}: {len(files)} images in {image_dir} but {len(poses)} poses")
    frames = np.empty((len(files), height, width, 3), dtype=np.uint8)
    for i, path in enumerate(tqdm(files, desc=f"sequence {sequence}", disable=not progress)):
        frames[i] = resize_frames([read_image(path)], height, width)[0]
    return frames, poses
