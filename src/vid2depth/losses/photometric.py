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

    On the CPU, torch's avg_pool2d and its backward visit a 3x3 window per output element; the
    separable sums here ran forward + backward about 6x faster on SSIM's `(16, 3, 128, 416)`
    inputs (1 thread), and the pooling had been the largest part of SSIM's time. The backward is
    the adjoint: each window's gradient spread over its 9 pixels, i.e. the 3x3 sums of the
    zero-padded gradient.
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


class _SsimDissimilarity(torch.autograd.Function):
    """`clip((1 - SSIM) / 2, 0, 1)` averaged over channels, `(B, C, H, W) x 2 -> (B, 1, H-2, W-2)`,
    with its gradient written out. Autograd's graph of the same formula keeps every intermediate
    and differentiates op by op; this keeps the inputs and seven window maps and spreads the
    window gradients with one 3x3 sum (SSIM forward + backward over a 128x416 step's four scales,
    1 thread: 143 vs 153 ms through autograd on the same separable sums, 375 ms before either).

    SSIM needs the two variances only as their sum, so four window means suffice:
    `SSIM = a b / (c d)` with `a = 2 mu_x mu_y + C1`, `b = 2 (E[xy] - mu_x mu_y) + C2`,
    `c = mu_x^2 + mu_y^2 + C1` and `d = E[x^2 + y^2] - (mu_x^2 + mu_y^2) + C2`. Its partial
    derivatives by the window means are
    `dS/dmu_x = (2 mu_y (b - a) - 2 mu_x S (d - c)) / (c d)`, `dS/dE[xy] = 2 a / (c d)` and
    `dS/dE[x^2 + y^2] = -S / d`; a window mean's gradient reaches each of its 9 pixels with
    weight 1/9 (and `E[xy]`'s times `y`, `E[x^2 + y^2]`'s times `2 x`). The clip passes the
    gradient where `-1 <= S <= 1`, as `clamp`'s does.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        mu_x = _box_sum3x3(x).mul_(1 / 9)
        mu_y = _box_sum3x3(y).mul_(1 / 9)
        mean_squares = _box_sum3x3(torch.addcmul(x * x, y, y)).mul_(1 / 9)  # E[x^2 + y^2]
        mean_xy = _box_sum3x3(x * y).mul_(1 / 9)
        mu_xy = mu_x * mu_y
        mu_squares = torch.addcmul(mu_x * mu_x, mu_y, mu_y)
        a = mu_xy.mul(2).add_(SSIM_C1)
        b = mean_xy.sub_(mu_xy).mul_(2).add_(SSIM_C2)
        c = mu_squares.add(SSIM_C1)
        d = mean_squares.sub_(mu_squares).add_(SSIM_C2)  # sigma_x + sigma_y + C2
        ssim = (a * b).div_(c * d)
        ctx.save_for_backward(x, y, mu_x, mu_y, a, b, c, d, ssim)
        return ((1 - ssim) / 2).clamp_(0, 1).mean(dim=1, keepdim=True)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:  # type: ignore[override]
        x, y, mu_x, mu_y, a, b, c, d, ssim = ctx.saved_tensors
        want_x, want_y = ctx.needs_input_grad
        # dL/dS per channel, with the channel mean's 1/C, the -1/2 and the window means' 1/9.
        grad_ssim = ((ssim >= -1) & (ssim <= 1)).to(ssim.dtype).mul_(grad).mul_(-1 / (18 * x.shape[1]))
        over_cd = grad_ssim / (c * d)
        b_minus_a, d_minus_c = b - a, d - c
        # The gradients by the window means E[x^2 + y^2], E[xy], mu_x (if wanted), mu_y (if
        # wanted), each zero-padded by 2 pixels, so that one 3x3 sum spreads them over their
        # windows' pixels.
        height, width = x.shape[-2:]
        windows = grad.new_empty(2 + want_x + want_y, *x.shape[:2], height + 2, width + 2)
        for border in (windows[..., :2, :], windows[..., -2:, :], windows[..., :2], windows[..., -2:]):
            border.zero_()
        inner = windows[..., 2:-2, 2:-2]
        torch.mul(grad_ssim, ssim, out=inner[0]).div_(d).neg_()
        torch.mul(over_cd, a, out=inner[1]).mul_(2)
        for row, (mu_own, mu_other) in enumerate(((mu_x, mu_y),) * want_x + ((mu_y, mu_x),) * want_y, start=2):
            torch.mul(mu_other, b_minus_a, out=inner[row]).sub_(mu_own * ssim * d_minus_c).mul_(over_cd).mul_(2)
        spread = _box_sum3x3(windows)  # (2 + want_x + want_y, B, C, H, W)
        grad_x = torch.addcmul(spread[2], x, spread[0], value=2).addcmul_(y, spread[1]) if want_x else None
        grad_y = torch.addcmul(spread[-1], y, spread[0], value=2).addcmul_(x, spread[1]) if want_y else None
        return grad_x, grad_y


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
    dissimilarity = _SsimDissimilarity.apply(x, y)
    if mask is None:
        return dissimilarity
    return dissimilarity * pool_mask(mask)
