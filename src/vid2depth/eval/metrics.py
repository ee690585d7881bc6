"""Depth metrics as the field's evaluation code computes them, in one place.

The protocol follows SfMLearner's `kitti_eval/eval_depth.py` and monodepth2's
`evaluate_depth.py` (the code behind the tables the paper compares against):

1. valid pixels: ``min_depth < gt < max_depth`` (strict on both sides), intersected with the
   Garg crop for KITTI (`garg_crop_mask`) and with any extra mask;
2. per-image median scaling: the prediction is multiplied by ``median(gt) / median(pred)`` over
   the valid pixels (monocular depth is known only up to scale);
3. the prediction is clamped to ``[min_depth, max_depth]``;
4. the seven metrics over the valid pixels (`METRIC_NAMES`), then averaged over images.

Optionally the metrics are also given per region of the image (e.g. moving objects and the
static scene): each region's valid pixels, scaled by the whole image's median ratio (a scale per
region would hide a region's error of scale, such as a moving car predicted far too far).

Ground truth and prediction are numpy arrays ``(H, W)`` of the same size: resizing the
prediction to the ground-truth size is the caller's job (see `vid2depth.eval.kitti_depth`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MIN_DEPTH: float = 1e-3
"""Smallest valid depth in metres; also the lower clamp of the prediction (SfMLearner's default)."""
MAX_DEPTH: float = 80.0
"""The standard depth cap in metres; tables also report a 50 m cap."""

GARG_CROP: tuple[float, float, float, float] = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
"""(top, bottom, left, right) of the crop of Garg et al. (ECCV 2016) as fractions of the
ground-truth height and width. On KITTI's 375x1242 images it keeps rows [153, 371) and
columns [44, 1197). The fractions are turned into pixel indices by truncation (``astype(np.int32)``) and
used as half-open slices, exactly as the reference code does."""

METRIC_NAMES: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""The seven metrics, in the paper's column order:

- ``abs_rel``  = mean(|gt - pred| / gt)
- ``sq_rel``   = mean((gt - pred)^2 / gt)
- ``rmse``     = sqrt(mean((gt - pred)^2))                      (metres)
- ``rmse_log`` = sqrt(mean((log(gt) - log(pred))^2))
- ``a1, a2, a3`` = fraction of pixels with max(gt / pred, pred / gt) < 1.25, 1.25^2, 1.25^3
"""

DELTA_THRESHOLD: float = 1.25
"""Base of the three accuracy thresholds (1.25, 1.25^2, 1.25^3)."""


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """The Garg crop as a boolean mask `(H, W)` (True inside the crop), see `GARG_CROP`."""
    if height < 1 or width < 1:
        raise ValueError(f"crop size must be positive, got {height}x{width}")
    top, bottom, left, right = (
        np.array(
            [GARG_CROP[0] * height, GARG_CROP[1] * height, GARG_CROP[2] * width, GARG_CROP[3] * width]
        ).astype(np.int32)
    )
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def valid_mask(
    gt: np.ndarray,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    crop: str | None = "garg",
    extra_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels that count: ``min_depth < gt < max_depth``, inside the crop and `extra_mask`. `(H, W)` bool."""
    gt = np.asarray(gt)
    if gt.ndim != 2:
        raise ValueError(f"ground-truth depth must have shape (H, W), got {gt.shape}")
    mask = (gt > min_depth) & (gt < max_depth)
    if crop == "garg":
        mask &= garg_crop_mask(*gt.shape)
    elif crop is not None:
        raise ValueError(f"crop must be 'garg' or None, got {crop!r}")
    if extra_mask is not None:
        extra_mask = np.asarray(extra_mask, dtype=bool)
        if extra_mask.shape != gt.shape:
            raise ValueError(f"extra_mask shape {extra_mask.shape} != ground-truth shape {gt.shape}")
        mask &= extra_mask
    return mask


def median_scale(gt: np.ndarray, pred: np.ndarray) -> float:
    """The per-image scale ``median(gt) / median(pred)`` over the given (already masked) values."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape:
        raise ValueError(f"gt shape {gt.shape} != pred shape {pred.shape}")
    if gt.size == 0:
        raise ValueError("median scaling needs at least one valid pixel")
    pred_median = float(np.median(pred))
    if not pred_median > 0:
        raise ValueError(f"median of the prediction must be positive, got {pred_median}")
    return float(np.median(gt)) / pred_median


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """The seven metrics (`METRIC_NAMES`) of two 1-D arrays of positive depths."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < DELTA_THRESHOLD)),
        "a2": float(np.mean(thresh < DELTA_THRESHOLD**2)),
        "a3": float(np.mean(thresh < DELTA_THRESHOLD**3)),
    }


def depth_spread(depth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Spread of one depth map: its standard deviation over its mean (coefficient of variation).

    Scale-free, so a monocular prediction and its ground truth compare directly; a collapsed
    depth network (one depth everywhere) has a spread near 0.

    Args:
        depth: `(H, W)` positive depths.
        mask: optional `(H, W)` bool, the pixels that count (all when None).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    values = depth if mask is None else depth[np.asarray(mask, dtype=bool)]
    if values.size == 0:
        raise ValueError("depth spread needs at least one pixel")
    mean = float(values.mean())
    if not mean > 0:
        raise ValueError(f"depth spread needs a positive mean depth, got {mean}")
    return float(values.std()) / mean


def compute_depth_metrics(
    gt: np.ndarray,
    pred: np.ndarray,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    median_scaling: bool = True,
    crop: str | None = "garg",
    extra_mask: np.ndarray | None = None,
    regions: dict[str, np.ndarray] | None = None,
) -> dict[str, float] | None:
    """Metrics of one image, or None when no pixel is valid (the caller counts it as excluded).

    Args:
        gt: ground-truth depth `(H, W)`, metres, 0 (or anything outside the cap) where unknown.
        pred: predicted depth `(H, W)`, same size as `gt` (up to scale if `median_scaling`).
        min_depth, max_depth: the valid range of `gt` and the clamp of the prediction.
        median_scaling: multiply the prediction by ``median(gt) / median(pred)`` first.
        crop: ``"garg"`` for KITTI, None for dense ground truth.
        extra_mask: optional `(H, W)` bool, True where a pixel may count.
        regions: optional ``{region: (H, W) bool}``; each region is scored on its valid pixels
            with the whole image's scale.

    Returns:
        ``{name: value for name in METRIC_NAMES}`` plus ``"scale"``, the ratio applied
        (1.0 without median scaling), and ``"num_pixels"``; with `regions` also ``"regions"``:
        ``{region: the metrics, "num_pixels" and "median_ratio" (median of scaled prediction
        over ground truth) of its pixels, or None where it has no valid pixel}``.
    """
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape:
        raise ValueError(f"prediction shape {pred.shape} != ground-truth shape {gt.shape}; resize first")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    if not np.all(np.isfinite(pred)):
        raise ValueError("prediction contains non-finite values")
    mask = valid_mask(gt, min_depth, max_depth, crop, extra_mask)
    if not mask.any():
        return None
    gt_valid = gt[mask]
    pred_valid = pred[mask]
    scale = median_scale(gt_valid, pred_valid) if median_scaling else 1.0
    pred_valid = np.clip(pred_valid * scale, min_depth, max_depth)
    metrics: dict[str, float] = depth_errors(gt_valid, pred_valid)
    metrics["scale"] = scale
    metrics["num_pixels"] = int(mask.sum())
    if regions is not None:
        metrics["regions"] = {}
        for name, region in regions.items():
            region = np.asarray(region, dtype=bool)
            if region.shape != gt.shape:
                raise ValueError(f"region {name!r} shape {region.shape} != ground-truth shape {gt.shape}")
            inside = region[mask]
            if not inside.any():
                metrics["regions"][name] = None
                continue
            region_metrics = depth_errors(gt_valid[inside], pred_valid[inside])
            region_metrics["num_pixels"] = int(inside.sum())
            region_metrics["median_ratio"] = float(np.median(pred_valid[inside] / gt_valid[inside]))
            metrics["regions"][name] = region_metrics
    return metrics


def average_metrics(per_image: Sequence[dict[str, float] | None]) -> dict[str, float]:
    """Mean of each metric over the images that had valid pixels.

    Entries that are None (no valid pixel) are excluded and counted. Besides the means the
    result holds ``count`` (images averaged), ``excluded`` (images dropped), and
    ``scale_median`` / ``scale_std``: the median of the per-image scale ratios and the standard
    deviation of the ratios divided by that median (monodepth2's "Scaling ratios" line). With
    no valid image at all the means are NaN and ``count`` is 0. Where the images have
    ``"regions"``, ``regions`` holds each region's averages over the images that have pixels
    in it (and its mean ``median_ratio``), the same way.
    """
    kept = [m for m in per_image if m is not None]
    result: dict[str, float] = {}
    for name in METRIC_NAMES:
        result[name] = float(np.mean([m[name] for m in kept])) if kept else float("nan")
    result["count"] = len(kept)
    result["excluded"] = len(per_image) - len(kept)
    scales = np.array([m["scale"] for m in kept if "scale" in m], dtype=np.float64)
    if scales.size:
        median = float(np.median(scales))
        result["scale_median"] = median
        result["scale_std"] = float(np.std(scales / median))
    else:
        result["scale_median"] = float("nan")
        result["scale_std"] = float("nan")
    names = {name: None for m in kept for name in m.get("regions", {})}
    if names:
        result["regions"] = {}
        for name in names:
            per_region = [m["regions"].get(name) for m in kept if "regions" in m]
            averaged = average_metrics(per_region)
            present = [r for r in per_region if r is not None]
            averaged["median_ratio"] = float(np.mean([r["median_ratio"] for r in present])) if present else float("nan")
            for key in ("scale_median", "scale_std"):
                del averaged[key]  # a region has the image's scale, reported once above
            result["regions"][name] = averaged
    return result
