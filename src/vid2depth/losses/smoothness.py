"""Edge-aware smoothness of disparity, as per-pixel maps before reduction."""

from __future__ import annotations

import torch

from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape


@float32_island
def smoothness_map(
    disp: torch.Tensor, image: torch.Tensor, normalize: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """First-order disparity gradients, damped where the image has edges.

    `|d_x disp| * exp(-mean_c |d_x I|)` and the same in `y`, with forward differences between
    neighbouring pixels. It acts on disparity, not depth, as the release: depth gradients blow up
    far away where disparity is near zero.

    Args:
        disp: `(B, 1, H, W)` disparity.
        image: `(B, C, H, W)` the image the disparity belongs to, at the same size.
        normalize: divide each disparity map by its mean first (as monodepth2 does), so that the
            term cannot be lowered by shrinking all disparities at once, which monocular training
            is otherwise free to do since its scale is arbitrary. The release used raw disparity.
    Returns:
        `(smooth_x (B, 1, H, W - 1), smooth_y (B, 1, H - 1, W))`, entry `[v, u]` of `smooth_x`
        between pixels `(v, u)` and `(v, u + 1)`. The maps differ in size, so they are returned
        apart; the release's loss is `smooth_x.mean() + smooth_y.mean()`.
    """
    dims = check_shape(disp, ("B", 1, "H", "W"), "disp")
    check_shape(image, ("B", "C", "H", "W"), "image", dims)
    if normalize:
        disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp(min=1e-7)
    disp_dx = disp[..., :, 1:] - disp[..., :, :-1]
    disp_dy = disp[..., 1:, :] - disp[..., :-1, :]
    image_dx = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1, keepdim=True)
    image_dy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1, keepdim=True)
    return disp_dx.abs() * torch.exp(-image_dx), disp_dy.abs() * torch.exp(-image_dy)
