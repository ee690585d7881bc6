"""Inverse warping: rebuild a target view by sampling a source image through depth and pose."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vid2depth.geometry.camera import MIN_DEPTH, invert_intrinsics, pixel_grid
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape


MASK_TOLERANCE_PX = 1e-3
"""Slack at the image border for rounding error: a point that projects to u = -1e-7 is inside.
Sampling uses border padding, so within this slack the sample equals the border pixel."""


def pixels_to_grid(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Absolute pixel coordinates `(B, H, W, 2)` to `grid_sample`'s `[-1, 1]` grid.

    Pairs with `align_corners=True`: `u = 0` maps to -1 and `u = W - 1` to +1, the centres of the
    first and last pixels, matching the absolute pixel convention.
    """
    scale = pixels.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return pixels * scale - 1.0


def principled_mask(pixels: torch.Tensor, in_front: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """1 where every bilinear neighbour that carries weight lies inside the source image.

    Args:
        pixels: `(B, H, W, 2)` source-image coordinates `(u, v)`.
        in_front: `(B, H, W)` bool, point in front of the source camera.
    Returns:
        `(B, 1, H, W)` float mask in {0, 1}.
    """
    u, v = pixels[..., 0], pixels[..., 1]
    tol = MASK_TOLERANCE_PX
    inside = (u >= -tol) & (u <= width - 1 + tol) & (v >= -tol) & (v <= height - 1 + tol) & in_front
    return inside.unsqueeze(1).to(pixels.dtype)


@float32_island
def inverse_warp(
    src_image: torch.Tensor, tgt_depth: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rebuild the target view from the source image.

    Each target pixel is back-projected with its depth, moved into the source frame by
    `T_src_tgt` and projected with `K`; the source image is sampled there bilinearly. The three
    steps are folded into one: for a homogeneous target pixel `p`, the source camera sees
    `K (R depth K^-1 p + t) = depth (K R K^-1) p + K t`, one 3x3 matrix per example on the pixel
    grid. This equals `project(transform_points(T_src_tgt, backproject(depth, K^-1)), K)` within
    rounding (tested), and at 128x416 ran the warp's forward + backward about 1.6x faster on the
    CPU than the three batched 3x3 products per pixel it replaces.

    Args:
        src_image: `(B, C, H, W)`.
        tgt_depth: `(B, 1, H, W)` z-depth of the target view.
        T_src_tgt: `(B, 4, 4)` maps target-frame points into the source frame.
        K: `(B, 3, 3)` intrinsics at this resolution (shared by both views).
    Returns:
        warped `(B, C, H, W)` and the principled mask `(B, 1, H, W)`; where the mask is 0 the
        warped value is that of border padding and carries no meaning.
    """
    dims = check_shape(src_image, ("B", "C", "H", "W"), "src_image")
    check_shape(tgt_depth, ("B", 1, "H", "W"), "tgt_depth", dims)
    check_shape(T_src_tgt, ("B", 4, 4), "T_src_tgt", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    batch, height, width = dims["B"], dims["H"], dims["W"]
    rays_to_src = K @ T_src_tgt[:, :3, :3] @ invert_intrinsics(K)  # (B, 3, 3)
    grid = pixel_grid(height, width, tgt_depth.device, tgt_depth.dtype)
    u, v = grid[..., 0].reshape(1, 1, -1), grid[..., 1].reshape(1, 1, -1)  # (1, 1, H W) each
    rays = rays_to_src[..., 0:1] * u + rays_to_src[..., 1:2] * v + rays_to_src[..., 2:3]  # (B, 3, H W)
    camera = torch.addcmul(K @ T_src_tgt[:, :3, 3:], rays, tgt_depth.reshape(batch, 1, -1))  # (B, 3, H W)
    # K's last row is (0, 0, 1), so camera z is the point's z in the source frame; as in
    # `project`, it is clamped for the division and marks points behind the camera.
    z = camera[:, 2:3]
    pixels = (camera[:, :2] / z.clamp(min=MIN_DEPTH)).transpose(1, 2).reshape(batch, height, width, 2)
    in_front = (z > MIN_DEPTH).reshape(batch, height, width)
    warped = F.grid_sample(
        src_image, pixels_to_grid(pixels, height, width), mode="bilinear", padding_mode="border", align_corners=True
    )
    return warped, principled_mask(pixels, in_front, height, width)
