"""Evaluations that run the networks: KITTI Eigen depth, KITTI odometry ATE, the synthetic world.

The synthetic world has dense ground truth: every pixel's z-depth (0 for the sky) and every
camera pose. Its depth is scored with the same metrics as KITTI but without the Garg crop (a
crop for KITTI's velodyne coverage), with per-image median scaling; its ego-motion with the same
snippet ATE as KITTI odometry. Where every scene has moving-object masks (`synth
--moving-objects`), depth is also scored separately on the moving and the static pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from vid2depth.data.synthetic import Sequence as SyntheticSequence
from vid2depth.data.synthetic import load_sequence
from vid2depth.data.synthetic.scene import VEHICLE_KINDS
from vid2depth.eval.depth import DEFAULT_CAPS, evaluate_depth_arrays
from vid2depth.eval.infer import DEFAULT_BATCH_SIZE, predict_depth, predict_snippet_motions, read_image, snippet_poses
from vid2depth.eval.kitti_depth import KittiFrame, VelodyneGroundTruth
from vid2depth.eval.kitti_odometry import load_odometry_sequence
from vid2depth.eval.pose import ate_over_snippets, snippet_starts


def predict_kitti_depth(
    depth_net: nn.Module,
    root: str | Path,
    frames: Sequence[KittiFrame],
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
) -> np.ndarray:
    """Depth `(N, height, width)` of the test frames, in test-list order."""
    root = Path(root)
    out = []
    for start in tqdm(range(0, len(frames), batch_size), desc="depth", disable=not progress):
        images = [read_image(frame.image_path(root)) for frame in frames[start : start + batch_size]]
        out.append(predict_depth(depth_net, images, height, width, device, batch_size, shape="squash"))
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
    gts = VelodyneGroundTruth(root, frames)
    return evaluate_depth_arrays(
        gts, list(predictions), caps, crop="garg", names=[f.name for f in frames], progress=progress
    )


def evaluate_pose_snippets(
    pose_net: nn.Module,
    frames: np.ndarray | Sequence[np.ndarray],
    gt_poses: np.ndarray,
    seq_length: int,
    height: int,
    width: int,
    device: str | torch.device | None = None,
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
    motions = predict_snippet_motions(pose_net, frames, starts, seq_length, height, width, device, batch_size, progress,
                                     shape="squash")
    return ate_over_snippets(gt_poses, snippet_poses(motions))


def evaluate_kitti_odometry(
    pose_net: nn.Module,
    root: str | Path,
    sequences: Sequence[str],
    seq_length: int,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = True,
) -> dict[str, dict]:
    """ATE per KITTI odometry sequence: ``{sequence: ate_over_snippets result}``."""
    results = {}
    for sequence in sequences:
        frames, poses = load_odometry_sequence(root, sequence, height, width, progress)
        results[sequence] = evaluate_pose_snippets(
            pose_net, frames, poses, seq_length, height, width, device, batch_size, progress
        )
    return results


SYNTHETIC_SPLITS: tuple[str, ...] = ("train", "val", "test")
"""Scene splits of a synthetic dataset; its scenes are `sequences/<split>_NNN`."""


def synthetic_sequence_dirs(root: str | Path, split: str = "test") -> list[Path]:
    """The sequence folders to evaluate: `root` itself if it is one (it holds poses.txt), else the
    `split` scenes of the dataset at `root`, sorted by name."""
    root = Path(root)
    if split not in SYNTHETIC_SPLITS:
        raise ValueError(f"split must be one of {SYNTHETIC_SPLITS}, got {split!r}")
    if (root / "poses.txt").is_file():
        return [root]
    sequences = root / "sequences"
    if not sequences.is_dir():
        raise FileNotFoundError(
            f"{root} is neither a synthetic dataset (no sequences/ folder) nor a sequence folder (no poses.txt)"
        )
    dirs = sorted(p for p in sequences.iterdir() if p.is_dir() and p.name.startswith(f"{split}_"))
    if not dirs:
        raise ValueError(f"{sequences}: no {split} scenes ({split}_NNN folders)")
    return dirs


def evaluate_synthetic_depth(
    depth_net: nn.Module,
    root: str | Path,
    height: int,
    width: int,
    caps: Sequence[float] = DEFAULT_CAPS,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    split: str = "test",
    progress: bool = True,
) -> dict:
    """Depth metrics over every frame of the split's scenes (see the module doc)."""
    gts, preds, names, sequences = [], [], [], []
    for directory in synthetic_sequence_dirs(root, split):
        sequence = load_sequence(directory)
        preds.extend(predict_depth(depth_net, sequence.frames, height, width, device, batch_size, progress, shape="squash"))
        gts.extend(sequence.depths)
        names.extend(f"{directory.name}/{k:06d}" for k in range(len(sequence.depths)))
        sequences.append(sequence)
    return evaluate_depth_arrays(gts, preds, caps, crop=None, names=names, regions=moving_regions(sequences))


def evaluate_synthetic_depth_predictions(
    root: str | Path, predictions: np.ndarray | Sequence[np.ndarray], caps: Sequence[float] = DEFAULT_CAPS,
    split: str = "test",
) -> dict:
    """Depth metrics of saved predictions: one map per frame, scenes in name order, frames in order."""
    gts, names, sequences = [], [], []
    for directory in synthetic_sequence_dirs(root, split):
        sequence = load_sequence(directory)
        gts.extend(sequence.depths)
        names.extend(f"{directory.name}/{k:06d}" for k in range(len(sequence.depths)))
        sequences.append(sequence)
    if len(predictions) != len(gts):
        raise ValueError(
            f"{len(predictions)} predictions for {len(gts)} frames of the {split} scenes of {root}; "
            "a prediction array must hold one depth map per frame, scenes in name order"
        )
    return evaluate_depth_arrays(gts, list(predictions), caps, crop=None, names=names,
                                 regions=moving_regions(sequences))


def moving_regions(sequences: Sequence[SyntheticSequence]) -> list[dict[str, np.ndarray]] | None:
    """Per frame of the sequences, in order, ``{"moving": mask, "static": ~mask}``, and where every
    sequence's masks tell the vehicles' kinds, one region per kind too (``"lead"``: the cars ahead
    at the camera's speed, whose depth the paper's loss drives to infinity; ``"oncoming"``,
    ``"crossing"``); None unless every sequence has moving-object masks (a mix would average
    unlike things)."""
    if not sequences or any(sequence.moving is None for sequence in sequences):
        return None
    with_kinds = all(sequence.vehicle_kind is not None for sequence in sequences)
    regions = []
    for sequence in sequences:
        for k, mask in enumerate(sequence.moving):
            frame = {"moving": mask, "static": ~mask}
            if with_kinds:
                frame.update({kind: sequence.vehicle_kind[k] == i for i, kind in enumerate(VEHICLE_KINDS)})
            regions.append(frame)
    return regions


def evaluate_synthetic_pose(
    pose_net: nn.Module,
    root: str | Path,
    seq_length: int,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    split: str = "test",
    progress: bool = True,
) -> dict[str, dict]:
    """Snippet ATE per scene of the split: ``{scene: ate_over_snippets result}``."""
    results = {}
    for directory in synthetic_sequence_dirs(root, split):
        sequence = load_sequence(directory)
        results[directory.name] = evaluate_pose_snippets(
            pose_net, sequence.frames, sequence.poses, seq_length, height, width, device, batch_size, progress
        )
    return results
