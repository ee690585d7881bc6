"""Surface normals of organized point clouds (used by point-to-plane ICP)."""

from __future__ import annotations

import torch

from vid2depth.geometry.camera import MIN_DEPTH
from vid2depth.geometry.shapes import check_shape


def estimate_normals(points: torch.Tensor, min_depth: float = MIN_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit normals from central differences on the pixel grid.

    The normal at pixel `(v, u)` is the cross product of the horizontal difference
    `P[v, u+1] - P[v, u-1]` and the vertical one `P[v+1, u] - P[v-1, u]`, flipped where needed so
    that it faces the camera (`n . p < 0`).

    Args:
        points: `(B, H, W, 3)` organized cloud in its camera frame.
        min_depth: points with `z <= min_depth` (or non-finite) are invalid.
    Returns:
        normals `(B, H, W, 3)` (zero where invalid) and valid `(B, H, W)` bool: False on the image
        border, where any of the four neighbours is invalid, or where the differences are degenerate.
    """
    check_shape(points, ("B", "H", "W", 3), "points")
    ok = torch.isfinite(points).all(-1) & (points[..., 2] > min_depth)
    # Invalid points become the origin (z = 0 <= min_depth), which the kernel treats as invalid.
    clean = torch.where(ok.unsqueeze(-1), points, torch.zeros_like(points))
    normals, valid = normals_components_first(clean.permute(0, 3, 1, 2).contiguous(), min_depth)
    return normals.permute(0, 2, 3, 1), valid > 0


def _squared_norm(points: torch.Tensor) -> torch.Tensor:
    """`(B, 3, ...)` -> `(B, ...)` squared norms."""
    x, y, z = points.unbind(1)
    return torch.mul(x, x).addcmul_(y, y).addcmul_(z, z)


def _above(x: torch.Tensor, threshold: float) -> torch.Tensor:
    """`x > threshold` as a float flag in {0, 1} (False for NaN), without a boolean tensor."""
    return torch.gt(x, threshold, out=torch.empty_like(x))


def normals_components_first(points: torch.Tensor, min_depth: float = MIN_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """The normals of `estimate_normals` for a finite, components-first cloud: `(B, 3, H, W)` ->
    normals `(B, 3, H, W)` and validity `(B, H, W)` as a float flag. Invalid points must have
    `z <= min_depth` (ICP hands it such clouds; `estimate_normals` sanitises its input first).

    Every product and norm runs on contiguous planes rather than on the last axis of
    `(B, H, W, 3)`, and no boolean tensors are made: over 10x faster on the CPU.
    """
    B, _, H, W = points.shape
    ok = _above(points[:, 2], min_depth)  # (B, H, W)
    du = points[:, :, 1:-1, 2:] - points[:, :, 1:-1, :-2]  # (B, 3, H-2, W-2): the interior pixels
    dv = points[:, :, 2:, 1:-1] - points[:, :, :-2, 1:-1]
    (ux, uy, uz), (vx, vy, vz) = du.unbind(1), dv.unbind(1)
    normals = torch.empty_like(points)
    for border in (normals[:, :, 0], normals[:, :, -1], normals[:, :, :, 0], normals[:, :, :, -1]):
        border.zero_()
    inner = normals[:, :, 1:-1, 1:-1]  # du x dv, written in place
    torch.mul(uy, vz, out=inner[:, 0]).addcmul_(uz, vy, value=-1)
    torch.mul(uz, vx, out=inner[:, 1]).addcmul_(ux, vz, value=-1)
    torch.mul(ux, vy, out=inner[:, 2]).addcmul_(uy, vx, value=-1)
    norm = _squared_norm(inner).sqrt_()
    du_dv = (_squared_norm(du) * _squared_norm(dv)).sqrt_().clamp_(min=1e-30)
    valid = torch.zeros_like(ok)
    inner_valid = valid[:, 1:-1, 1:-1]
    torch.mul(ok[:, 1:-1, 1:-1], ok[:, 1:-1, 2:], out=inner_valid)
    inner_valid.mul_(ok[:, 1:-1, :-2]).mul_(ok[:, 2:, 1:-1]).mul_(ok[:, :-2, 1:-1])
    # Reject near-parallel differences (grazing edges, duplicate points), as estimate_normals.
    inner_valid.mul_(torch.gt(norm, du_dv.mul_(1e-6), out=du_dv)).mul_(_above(norm, 0.0))
    (nx, ny, nz), (px, py, pz) = inner.unbind(1), points[:, :, 1:-1, 1:-1].unbind(1)
    away = _above(torch.mul(nx, px).addcmul_(ny, py).addcmul_(nz, pz), 0.0)  # 1 where n . p > 0
    factor = away.mul_(-2).add_(1).mul_(inner_valid).div_(norm.clamp_(min=1e-30))  # +-valid/|n|
    inner.mul_(factor[:, None])
    return normals, valid
