"""Depth evaluation over a set of images: resizing, caps, averaging, the paper's table."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from vid2depth.choices import DEFAULT_CAPS
from vid2depth.eval.metrics import METRIC_NAMES, MIN_DEPTH, average_metrics, compute_depth_metrics
from vid2depth.fileio import atomic_write


TABLE_HEADER = "| Method | Cap | Abs Rel | Sq Rel | RMSE | RMSE log | δ<1.25 | δ<1.25² | δ<1.25³ |"


def resize_depth(depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinearly resize a depth map `(h, w)` to `(height, width)`.

    Half-pixel-centre bilinear interpolation (``align_corners=False``), which for upsampling
    equals OpenCV's ``INTER_LINEAR`` that SfMLearner's ``kitti_eval`` applies to predicted depth.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if depth.shape == (height, width):
        return depth
    tensor = torch.from_numpy(np.ascontiguousarray(depth))[None, None]
    resized = F.interpolate(tensor, size=(height, width), mode="bilinear", align_corners=False)
    return resized[0, 0].numpy()


def evaluate_depth_arrays(
    gts: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    caps: Sequence[float] = DEFAULT_CAPS,
    crop: str | None = "garg",
    median_scaling: bool = True,
    min_depth: float = MIN_DEPTH,
    names: Sequence[str] | None = None,
    progress: bool = False,
    regions: Sequence[dict[str, np.ndarray]] | None = None,
) -> dict:
    """Evaluate predictions against ground truth, image by image, for each depth cap.

    Args:
        gts: ground-truth depth maps `(H_i, W_i)`, 0 where unknown; any sequence, read once
            each in order (so it may generate the maps lazily).
        preds: predicted depth maps `(h_i, w_i)` in the same order, resized to the ground-truth
            size here.
        caps: depth caps (max_depth) to evaluate at.
        crop: "garg" for KITTI, None for dense ground truth.
        names: optional per-image names for the excluded-image report.
        regions: optional, per image, ``{region: (H_i, W_i) bool}`` (e.g. moving objects and
            the static scene), scored as `compute_depth_metrics` does.

    Returns:
        ``{"caps": {str(cap): averaged metrics}, "excluded": {str(cap): [names]}, "count": n}``;
        an image with no valid pixel at a cap is excluded from that cap's averages and listed.
        With `regions`, each cap's averages hold ``"regions"`` (see `average_metrics`).
    """
    if len(gts) != len(preds):
        raise ValueError(
            f"{len(preds)} predictions for {len(gts)} ground-truth frames; they must match in "
            "number and order (the test list's order)"
        )
    if names is not None and len(names) != len(gts):
        raise ValueError(f"{len(names)} names for {len(gts)} frames")
    if regions is not None and len(regions) != len(gts):
        raise ValueError(f"region masks for {len(regions)} frames, but {len(gts)} ground-truth frames")
    if len(gts) == 0:
        raise ValueError("nothing to evaluate: no frames")
    names = [str(i) for i in range(len(gts))] if names is None else list(names)
    per_cap: dict[str, list] = {_cap_key(cap): [] for cap in caps}
    per_image_regions = [None] * len(names) if regions is None else regions
    for gt, pred, name, image_regions in tqdm(zip(gts, preds, names, per_image_regions), total=len(names),
                                              desc="evaluate", disable=not progress):
        gt = np.asarray(gt)
        if gt.ndim != 2:
            raise ValueError(f"{name}: ground truth must have shape (H, W), got {gt.shape}")
        pred = resize_depth(pred, *gt.shape)
        if not np.all(np.isfinite(pred)):
            raise ValueError(f"{name}: prediction contains non-finite values")
        for cap in caps:
            per_cap[_cap_key(cap)].append(
                compute_depth_metrics(gt, pred, min_depth, cap, median_scaling, crop, regions=image_regions)
            )
    return {
        "caps": {key: average_metrics(values) for key, values in per_cap.items()},
        "excluded": {
            key: [name for name, m in zip(names, values) if m is None] for key, values in per_cap.items()
        },
        "count": len(gts),
    }


def _cap_key(cap: float) -> str:
    return f"{cap:g}"


def format_depth_table(results: dict, method: str = "vid2depth") -> str:
    """The paper's table layout (one row per cap) from `evaluate_depth_arrays` results."""
    lines = [TABLE_HEADER, "|" + "---|" * 9]
    for key, metrics in results["caps"].items():
        cells = [f"{metrics[name]:.3f}" for name in METRIC_NAMES]
        lines.append(f"| {method} | {key} m | " + " | ".join(cells) + " |")
    for key, metrics in results["caps"].items():
        note = f"cap {key} m: {metrics['count']} images evaluated, {metrics['excluded']} excluded"
        if not math.isnan(metrics["scale_median"]):
            note += f"; scale ratio median {metrics['scale_median']:.3f}, std {metrics['scale_std']:.3f}"
        lines.append(note)
    return "\n".join(lines)


REGION_METRICS: tuple[str, ...] = ("abs_rel", "rmse", "a1", "median_ratio")
"""The columns of the per-region table: Abs Rel, RMSE, δ<1.25 and the median depth ratio."""


def format_region_table(results_by_method: dict[str, dict]) -> str:
    """Per-region metrics, one row per method, cap and region, of `evaluate_depth_arrays`
    results with regions (a region no image has pixels in is left out); "" when none has any."""
    lines = []
    for method, results in results_by_method.items():
        for key, metrics in results["caps"].items():
            for region, values in metrics.get("regions", {}).items():
                if not values["count"]:
                    continue  # e.g. no crossing vehicle in the test frames
                cells = [f"{values[name]:.3f}" for name in REGION_METRICS]
                lines.append(f"| {method} | {region} | {key} m | " + " | ".join(cells) + f" | {values['count']} |")
    if not lines:
        return ""
    header = ["| Method | Pixels | Cap | Abs Rel | RMSE | δ<1.25 | median depth ratio | images |", "|" + "---|" * 8]
    note = ("Each region is scored with its image's median scale; the depth ratio is the median of "
            "prediction / truth (1 = right distance, above 1 = too far).")
    return "\n".join(header + lines) + "\n\n" + note + "\n"


def write_json(results: dict, path) -> None:
    """Write results as JSON (NaN written as null, so every JSON reader accepts it); folders are created."""
    text = json.dumps(_nan_to_none(results), indent=2) + "\n"
    atomic_write(path, lambda handle: handle.write(text.encode()))


def _nan_to_none(value):
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
