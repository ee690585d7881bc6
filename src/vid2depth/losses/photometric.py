"""Photometric losses as per-pixel maps, before any reduction, so masks can be combined outside.

Both compare a warped (reconstructed) view with its target: masked L1 and SSIM dissimilarity.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
"""SSIM stabilisers `(K * L)^2` for images of dynamic range `L = 1`, K1 = 0.01, K2 = 0.03."""


@float32_island
def reconstruction_map(
    warped: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-pixel L1 photometric error, averaged over channels and weighted by a validity mask.

    Args:
        warped: `(B, C, H, W)` reconstruction of the target.
        target: `(B, C, H, W)`.
        mask: `(B, 1, H, W)` weights (the principled mask), or None for all ones.
    Returns:
        `(B, 1, H, W)`; its plain mean is the release's `mean(|warped - target| * mask)`.
    """
    dims = check_shape(warped, ("B", "C", "H", "W"), "warped")
    check_shape(target, ("B", "C", "H", "W"), "target", dims)
    error = (warped - target).abs().mean(dim=1, keepdim=True)
    if mask is None:
        return error
    check_shape(mask, ("B", 1, "H", "W"), "mask", dims)
    return error * mask


def _box_sum3x3(x: torch.Tensor) -> torch.Tensor:
    """Sums over 3x3 windows without padding, `(..., H, W) -> (..., H-2, W-2)`, as a row pass then a
    column pass of shifted adds (a fresh tensor; `x` is not modified)."""
    rows = x[..., :, :-2] + x[..., :, 1:-1]
    rows += x[..., :, 2:]
    out = rows[..., :-2, :] + rows[..., 1:-1, :]
    out += rows[..., 2:, :]
    return out


class _BoxMean3x3(torch.autograd.Function):
    """3x3 mean pooling without padding, equal to `F.avg_pool2d(x, 3, 1)` within float rounding.

    On the CPU, torch's avg_pool2d and its backward run a 3x3 window per output element; the
    separable sums here are about 10x faster at 128x416 (they were the largest part of SSIM's
    time). The backward is the adjoint: each window's gradient spread over its 9 pixels, i.e.
    the 3x3 sums of the zero-padded gradient.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return _box_sum3x3(x).mul_(1 / 9)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return _box_sum3x3(F.pad(grad, (2, 2, 2, 2))).mul_(1 / 9)


def box_mean3x3(x: torch.Tensor) -> torch.Tensor:
    """3x3 window means without padding ("VALID"), `(B, C, H, W) -> (B, C, H-2, W-2)`, `H, W >= 3`.

    Entry `[v, u]` is the mean of the window centred on pixel `(v + 1, u + 1)`, as
    `F.avg_pool2d(x, 3, 1)`, which it replaces for speed (see `_BoxMean3x3`).
    """
    check_shape(x, ("B", "C", "H", "W"), "x")
    if x.shape[-2] < 3 or x.shape[-1] < 3:
        raise ValueError(f"box_mean3x3 needs at least 3x3 pixels, got {x.shape[-2]}x{x.shape[-1]}")
    return _BoxMean3x3.apply(x)


def pool_mask(mask: torch.Tensor) -> torch.Tensor:
    """A mask on the grid of `ssim_map`: its 3x3 mean, no padding, `(B, 1, H, W) -> (B, 1, H-2, W-2)`.

    A window that straddles the mask's edge gets a fractional weight (as in the release; a 3x3
    minimum would drop such windows altogether).
    """
    check_shape(mask, ("B", 1, "H", "W"), "mask")
    return box_mean3x3(mask)


@float32_island
def ssim_map(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Structural dissimilarity `clip((1 - SSIM) / 2, 0, 1)` over 3x3 windows, channel-averaged.

    Means, variances and the covariance come from 3x3 mean pooling without padding ("VALID"),
    with population (biased) statistics, as the release. A float32 island
    (`vid2depth.geometry.precision`): the variance terms are differences of nearly equal squares,
    which half precision loses.

    Args:
        x, y: `(B, C, H, W)` images in `[0, 1]`, `H, W >= 3`.
        mask: optional `(B, 1, H, W)` validity mask, applied as `pool_mask(mask)`.
    Returns:
        `(B, 1, H - 2, W - 2)` in `[0, 1]`, 0 where the windows are identical; the entry
        `[v, u]` is the window centred on pixel `(v + 1, u + 1)`.
    """
    dims = check_shape(x, ("B", "C", "H", "W"), "x")
    check_shape(y, ("B", "C", "H", "W"), "y", dims)
    if dims["H"] < 3 or dims["W"] < 3:
        raise ValueError(f"ssim_map needs images of at least 3x3 pixels, got {dims['H']}x{dims['W']}")
    if mask is not None:
        check_shape(mask, ("B", 1, "H", "W"), "mask", dims)
    # SSIM needs the variances only as their sum, so four window means suffice, and each
    # product is formed once: SSIM's pooling and products are the largest part of the loss's
    # time (profiled at 128x416).
    mu_x = box_mean3x3(x)
    mu_y = box_mean3x3(y)
    mean_squares = box_mean3x3(torch.addcmul(x * x, y, y))  # E[x^2 + y^2]
    mean_xy = box_mean3x3(x * y)
    mu_xy = mu_x * mu_y
    mu_squares = torch.addcmul(mu_x * mu_x, mu_y, mu_y)
    numerator = (2 * mu_xy + SSIM_C1) * (2 * (mean_xy - mu_xy) + SSIM_C2)
    # sigma_x + sigma_y = E[x^2 + y^2] - (mu_x^2 + mu_y^2)
    denominator = (mu_squares + SSIM_C1) * (mean_squares - mu_squares + SSIM_C2)
    dissimilarity = ((1 - numerator / denominator) / 2).clamp(0, 1).mean(dim=1, keepdim=True)
    if mask is None:
        return dissimilarity
    return dissimilarity * pool_mask(mask)
