"""Evaluations that run the networks: KITTI Eigen depth, KITTI odometry ATE, the synthetic world."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from torch import nn
from tqdm import tqdm

from vid2depth.eval.depth import DEFAULT_CAPS, evaluate_depth_arrays
from vid2depth.eval.infer import DEFAULT_BATCH_SIZE, predict_depth, predict_snippet_motions, read_image, snippet_poses
from vid2depth.eval.kitti_depth import KittiFrame, load_ground_truth
from vid2depth.eval.kitti_odometry import load_odometry_sequence
from vid2depth.eval.pose import ate_over_snippets, snippet_starts


def predict_kitti_depth(
    depth_net: nn.Module,
    root: str | Path,
    frames: Sequence[KittiFrame],
    height: int,
    width: int,
    device=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
) -> np.ndarray:
    """Depth `(N, height, width)` of the test frames, in test-list order."""
    root = Path(root)
    out = []
    for start in tqdm(range(0, len(frames), batch_size), desc="depth", disable=not progress):
        images = [read_image(frame.image_path(root)) for frame in frames[start : start + batch_size]]
        out.append(predict_depth(depth_net, images, height, width, device, batch_size))
    return np.concatenate(out)


def evaluate_kitti_depth(
    root: str | Path,
    frames: Sequence[KittiFrame],
    predictions: np.ndarray | Sequence[np.ndarray],
    caps: Sequence[float] = DEFAULT_CAPS,
    progress: bool = True,
) -> dict:
    """The Eigen protocol: velodyne ground truth, Garg crop, median scaling, both caps.

    Args:
        predictions: predicted depth per test frame, in test-list order (any size; resized to
            the ground-truth size).
    """
    if len(predictions) != len(frames):
        raise ValueError(
            f"{len(predictions)} predictions for {len(frames)} frames in the test list; a prediction "
            "array must hold one depth map per test frame, in the list's order"
        )
    gts = load_ground_truth(root, frames, progress)
    return evaluate_depth_arrays(gts, list(predictions), caps, crop="garg", names=[f.name for f in frames])


def evaluate_pose_snippets(
    pose_net: nn.Module,
    frames: np.ndarray | Sequence[np.ndarray],
    gt_poses: np.ndarray,
    seq_length: int,
    height: int,
    width: int,
    device=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
) -> dict:
    """ATE over all snippets of `seq_length` frames of one sequence (see `vid2depth.eval.pose`).

    Args:
        frames: `(N, H, W, 3)` RGB uint8; gt_poses: `(N, 4, 4)` camera-to-world.
    """
    if len(frames) != len(gt_poses):
        raise ValueError(f"{len(frames)} frames but {len(gt_poses)} ground-truth poses")
    starts = list(snippet_starts(len(frames), seq_length))
    motions = predict_snippet_motions(pose_net, frames, starts, seq_length, height, width, device, batch_size, progress)
    return ate_over_snippets(gt_poses, snippet_poses(motions))


def evaluate_kitti_odometry(
    pose_net: nn.Module,
    root: str | Path,
    sequences: Sequence[str],
    seq_length: int,
    height: int,
    width: int,
    device=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
) -> dict[str, dict]:
    """ATE per KITTI odometry sequence: ``{sequence: ate_over_snippets result}``."""
    results = {}
    for sequence in sequences:
        frames, poses, _ = load_odometry_sequence(root, sequence, height, width, progress)
        results[sequence] = evaluate_pose_snippets(
            pose_net, frames, poses, seq_length, height, width, device, batch_size, progress
        )
    return results
