"""Pinhole camera: intrinsics handling, pixel grids, back-projection and projection.

Conventions (docs/conventions.md): OpenCV camera axes (x right, y down, z forward); pixel
coordinates are absolute with `(0, 0)` at the centre of the top-left pixel.
"""

from __future__ import annotations

import math

import torch

from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape

MIN_DEPTH = 1e-3
"""Points with z at or below this (in the camera frame) are behind or on the camera plane."""


def _as_batch(K: torch.Tensor) -> tuple[torch.Tensor, bool]:
    if K.dim() == 2:
        return K.unsqueeze(0), True
    return K, False


def validate_intrinsics(K: torch.Tensor, height: int | None = None, width: int | None = None) -> None:
    """Check intrinsics, raising ValueError that names the offending value.

    Args:
        K: `(3, 3)` or `(B, 3, 3)`.
        height, width: when given, the principal point must lie inside the image,
            `0 <= cx <= width - 1` and `0 <= cy <= height - 1`.
    """
    Kb, _ = _as_batch(K)
    check_shape(Kb, ("B", 3, 3), "K")
    for b in range(Kb.shape[0]):
        where = f"K[{b}]" if K.dim() == 3 else "K"
        k = Kb[b].detach().to("cpu", torch.float64)
        if not torch.isfinite(k).all():
            raise ValueError(f"{where} contains a non-finite value: {k.tolist()}")
        fx, fy, cx, cy = (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
        if fx <= 0:
            raise ValueError(f"{where}: focal length fx must be > 0, got {fx}")
        if fy <= 0:
            raise ValueError(f"{where}: focal length fy must be > 0, got {fy}")
        if k[1, 0] != 0 or k[2, 0] != 0 or k[2, 1] != 0 or k[2, 2] != 1:
            raise ValueError(f"{where}: last row must be [0, 0, 1] and K upper-triangular, got {k.tolist()}")
        if width is not None and not 0 <= cx <= width - 1:
            raise ValueError(f"{where}: principal point cx={cx} is outside the image width [0, {width - 1}]")
        if height is not None and not 0 <= cy <= height - 1:
            raise ValueError(f"{where}: principal point cy={cy} is outside the image height [0, {height - 1}]")


def make_intrinsics(
    fx: float, fy: float, cx: float, cy: float, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """`(3, 3)` intrinsics from focal lengths and principal point (pixels)."""
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)
    validate_intrinsics(K)
    return K


def intrinsics_from_hfov(width: int, height: int, hfov_deg: float) -> torch.Tensor:
    """Intrinsics from a horizontal field of view, principal point at the image centre.

    `fx = fy = (W / 2) / tan(hfov / 2)`, as the paper built them for its phone videos; with pixel
    centres at integers the centre of the image is `((W - 1) / 2, (H - 1) / 2)`.
    """
    if not 0 < hfov_deg < 180:
        raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {hfov_deg}")
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return make_intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics after resizing the image by `(sx, sy)` (new size / old size).

    A pixel centre `u` maps to `(u + 0.5) * sx - 0.5`, hence `cx' = sx * (cx + 0.5) - 0.5`.

    Args:
        K: `(..., 3, 3)`.
    """
    if not (sx > 0 and sy > 0):
        raise ValueError(f"resize factors must be > 0, got sx={sx}, sy={sy}")
    out = K.clone()
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def fields_of_view(K: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Horizontal and vertical fields of view in degrees of a `height x width` image, the inverse
    of `intrinsics_from_hfov`: `2 atan((W / 2) / fx)` and `2 atan((H / 2) / fy)`.

    Args:
        K: `(..., 3, 3)`.
    Returns:
        hfov, vfov, each `(...)`.
    """
    hfov = torch.rad2deg(2 * torch.atan(width / (2 * K[..., 0, 0])))
    vfov = torch.rad2deg(2 * torch.atan(height / (2 * K[..., 1, 1])))
    return hfov, vfov


def transfer_intrinsics(K: torch.Tensor, K_from: torch.Tensor, K_to: torch.Tensor) -> torch.Tensor:
    """`K` moved through the resize and crop that turned `K_from` into `K_to`.

    Resizing and cropping map pixels by `u -> sx u + tx`, `v -> sy v + ty`, which multiplies any
    zero-skew intrinsics from the left by `A = K_to K_from^-1`; this returns `A K`. So with
    `K_from` the data's reference intrinsics and `K_to` an augmented (zoomed, cropped) example's,
    `K`, the reference camera as learned, becomes that example's camera.

    Args:
        K, K_from, K_to: `(..., 3, 3)` zero-skew intrinsics, broadcast against each other.
    """
    return K_to @ invert_intrinsics(K_from) @ K


def crop_intrinsics(K: torch.Tensor, left: float, top: float) -> torch.Tensor:
    """Intrinsics after cropping away `left` columns and `top` rows. `K`: `(..., 3, 3)`."""
    out = K.clone()
    out[..., 0, 2] = K[..., 0, 2] - left
    out[..., 1, 2] = K[..., 1, 2] - top
    return out


def intrinsics_pyramid(K: torch.Tensor, num_scales: int) -> torch.Tensor:
    """Intrinsics of each scale `s` of an image pyramid resized by `1 / 2^s`.

    Args:
        K: `(B, 3, 3)` intrinsics of scale 0.
    Returns:
        `(B, S, 3, 3)`.
    """
    check_shape(K, ("B", 3, 3), "K")
    if num_scales < 1:
        raise ValueError(f"num_scales must be >= 1, got {num_scales}")
    return torch.stack([scale_intrinsics(K, 0.5**s, 0.5**s) for s in range(num_scales)], dim=1)


def invert_intrinsics(K: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of upper-triangular pinhole intrinsics. `K`: `(..., 3, 3)`."""
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy, skew = K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [
        torch.stack([1 / fx, -skew / (fx * fy), (skew * cy - cx * fy) / (fx * fy)], dim=-1),
        torch.stack([zero, 1 / fy, -cy / fy], dim=-1),
        torch.stack([zero, zero, one], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def pixel_grid(
    height: int, width: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Absolute pixel coordinates `(H, W, 2)`: `[..., 0] = u` (column), `[..., 1] = v` (row)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype or torch.float32),
        torch.arange(width, device=device, dtype=dtype or torch.float32),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


@float32_island
def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Organized point cloud from depth: `Q[b, v, u] = depth[b, 0, v, u] * K_inv [u, v, 1]^T`.

    Args:
        depth: `(B, 1, H, W)` z-depth.
        K_inv: `(B, 3, 3)`.
    Returns:
        points `(B, H, W, 3)` in the camera frame.
    """
    dims = check_shape(depth, ("B", 1, "H", "W"), "depth")
    check_shape(K_inv, ("B", 3, 3), "K_inv", dims)
    grid = pixel_grid(dims["H"], dims["W"], depth.device, depth.dtype)
    homogeneous = torch.cat([grid, torch.ones_like(grid[..., :1])], dim=-1)  # (H, W, 3)
    rays = torch.einsum("bij,hwj->bhwi", K_inv, homogeneous)  # (B, H, W, 3), z = 1
    return rays * depth.permute(0, 2, 3, 1)


@float32_island
def project(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points: `(B, H, W, 3)` (any organized or flat `(B, N, 3)` layout works too).
        K: `(B, 3, 3)`.
    Returns:
        pixels `(B, H, W, 2)` as `(u, v)`, computed with z clamped to at least `MIN_DEPTH` so they
        stay finite; in_front `(B, H, W)` bool, False where `z <= MIN_DEPTH` (behind the camera).
    """
    if points.dim() < 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, ..., 3), got {tuple(points.shape)}")
    check_shape(K, (points.shape[0], 3, 3), "K")
    flat = points.reshape(points.shape[0], -1, 3)
    camera = torch.einsum("bij,bnj->bni", K, flat)  # (B, N, 3)
    z = flat[..., 2:3]
    in_front = z[..., 0] > MIN_DEPTH
    # The homogeneous depth of K @ p equals p_z for pinhole K; clamping keeps gradients finite.
    pixels = camera[..., :2] / camera[..., 2:3].clamp(min=MIN_DEPTH)
    return pixels.reshape(*points.shape[:-1], 2), in_front.reshape(points.shape[:-1])


@float32_island
def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms: `p' = R p + t`.

    Args:
        T: `(B, 4, 4)`.
        points: `(B, ..., 3)`.
    Returns:
        `(B, ..., 3)`.
    """
    check_shape(T, (points.shape[0], 4, 4), "T")
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, ..., 3), got {tuple(points.shape)}")
    flat = points.reshape(points.shape[0], -1, 3)
    moved = torch.einsum("bij,bnj->bni", T[:, :3, :3], flat) + T[:, None, :3, 3]
    return moved.reshape(points.shape)
