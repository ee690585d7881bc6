"""Surface normals of organized point clouds (used by point-to-plane ICP)."""

from __future__ import annotations

import torch

from vid2depth.geometry.shapes import check_shape


def estimate_normals(points: torch.Tensor, min_depth: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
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
    pts = torch.where(ok.unsqueeze(-1), points, torch.zeros_like(points))
    du = torch.zeros_like(pts)
    dv = torch.zeros_like(pts)
    du[:, :, 1:-1] = pts[:, :, 2:] - pts[:, :, :-2]
    dv[:, 1:-1, :] = pts[:, 2:, :] - pts[:, :-2, :]
    neighbours = torch.zeros_like(ok)
    neighbours[:, 1:-1, 1:-1] = ok[:, 1:-1, 2:] & ok[:, 1:-1, :-2] & ok[:, 2:, 1:-1] & ok[:, :-2, 1:-1]
    normals = torch.cross(du, dv, dim=-1)
    norm = normals.norm(dim=-1)
    scale = (du.norm(dim=-1) * dv.norm(dim=-1)).clamp(min=1e-30)
    # Reject near-parallel differences (edges seen at grazing angles, duplicate points).
    valid = ok & neighbours & (norm > 1e-6 * scale) & (norm > 0)
    normals = normals / norm.clamp(min=1e-30).unsqueeze(-1)
    flip = (normals * pts).sum(-1, keepdim=True) > 0
    normals = torch.where(flip, -normals, normals)
    normals = torch.where(valid.unsqueeze(-1), normals, torch.zeros_like(normals))
    return normals, valid
