"""Rigid transforms: 6-vectors, 4x4 matrices, Euler angles and the SO(3) exponential map.

A pose vector is `(tx, ty, tz, rx, ry, rz)` with `R = Rx(rx) @ Ry(ry) @ Rz(rz)`, the
convention of the original release. `T_a_b` maps points of frame `b` into frame `a`.
"""

from __future__ import annotations

import math

import torch

from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape

_SMALL_ANGLE = 1e-4
"""Below this angle (radians) the exp/log maps switch to their Taylor expansions."""


def euler_to_rotation(angles: torch.Tensor) -> torch.Tensor:
    """Rotation matrices `Rx(rx) @ Ry(ry) @ Rz(rz)`.

    Args:
        angles: `(B, 3)` as `(rx, ry, rz)` radians.
    Returns:
        `(B, 3, 3)`.
    """
    check_shape(angles, ("B", 3), "angles")
    rx, ry, rz = angles.unbind(-1)
    cx, sx, cy, sy, cz, sz = rx.cos(), rx.sin(), ry.cos(), ry.sin(), rz.cos(), rz.sin()
    # Expanded product Rx @ Ry @ Rz.
    rows = [
        torch.stack([cy * cz, -cy * sz, sy], dim=-1),
        torch.stack([cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -sx * cy], dim=-1),
        torch.stack([sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def rotation_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Inverse of `euler_to_rotation`, with `ry` in `[-pi/2, pi/2]`.

    At gimbal lock (`|ry| = pi/2`) the split between `rx` and `rz` is not unique; `rz = 0` then.

    Args:
        R: `(B, 3, 3)`.
    Returns:
        `(B, 3)` as `(rx, ry, rz)`.
    """
    check_shape(R, ("B", 3, 3), "R")
    sy = R[:, 0, 2].clamp(-1.0, 1.0)
    ry = torch.asin(sy)
    cos_ry = torch.sqrt(R[:, 0, 0] ** 2 + R[:, 0, 1] ** 2)
    regular = cos_ry > 1e-6
    rx = torch.where(regular, torch.atan2(-R[:, 1, 2], R[:, 2, 2]), torch.atan2(R[:, 2, 1], R[:, 1, 1]))
    rz = torch.where(regular, torch.atan2(-R[:, 0, 1], R[:, 0, 0]), torch.zeros_like(ry))
    return torch.stack([rx, ry, rz], dim=-1)


@float32_island
def pose_vec_to_mat(vec: torch.Tensor) -> torch.Tensor:
    """`(B, 6)` pose vectors `(tx, ty, tz, rx, ry, rz)` to `(B, 4, 4)` transforms.

    Angles are clipped to `[-pi, pi]` as in the release.
    """
    check_shape(vec, ("B", 6), "pose vector")
    angles = vec[:, 3:].clamp(-math.pi, math.pi)
    top = torch.cat([euler_to_rotation(angles), vec[:, :3, None]], dim=-1)  # (B, 3, 4)
    bottom = torch.zeros_like(top[:, :1, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], dim=1)


def mat_to_pose_vec(T: torch.Tensor) -> torch.Tensor:
    """`(B, 4, 4)` rigid transforms to `(B, 6)` pose vectors."""
    check_shape(T, ("B", 4, 4), "T")
    return torch.cat([T[:, :3, 3], rotation_to_euler(T[:, :3, :3])], dim=-1)


@float32_island
def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Exact inverse of rigid transforms: `[R | t]^-1 = [R^T | -R^T t]`. `T`: `(B, 4, 4)`."""
    check_shape(T, ("B", 4, 4), "T")
    R_t = T[:, :3, :3].transpose(1, 2)
    top = torch.cat([R_t, -R_t @ T[:, :3, 3:]], dim=-1)
    return torch.cat([top, T[:, 3:, :]], dim=1)


@float32_island
def compose_poses(T_a_b: torch.Tensor, T_b_c: torch.Tensor) -> torch.Tensor:
    """`T_a_c = T_a_b @ T_b_c`. Both `(B, 4, 4)`."""
    dims = check_shape(T_a_b, ("B", 4, 4), "T_a_b")
    check_shape(T_b_c, ("B", 4, 4), "T_b_c", dims)
    return T_a_b @ T_b_c


def _skew(w: torch.Tensor) -> torch.Tensor:
    """`(B, 3)` -> `(B, 3, 3)` cross-product matrices."""
    zero = torch.zeros_like(w[:, 0])
    wx, wy, wz = w.unbind(-1)
    rows = [
        torch.stack([zero, -wz, wy], dim=-1),
        torch.stack([wz, zero, -wx], dim=-1),
        torch.stack([-wy, wx, zero], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


@float32_island
def so3_exp(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axis-angle `(B, 3)` (direction = axis, norm = angle) to `(B, 3, 3)`."""
    check_shape(axis_angle, ("B", 3), "axis_angle")
    theta2 = (axis_angle**2).sum(-1)
    theta = theta2.clamp(min=_SMALL_ANGLE**2).sqrt()
    small = theta2 < _SMALL_ANGLE**2
    # sin(t)/t and (1-cos(t))/t^2 with Taylor series near zero, so gradients stay finite.
    a = torch.where(small, 1 - theta2 / 6, theta.sin() / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - theta.cos()) / theta**2)
    K = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(K)
    return eye + a[:, None, None] * K + b[:, None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Inverse of `so3_exp` for angles in `[0, pi]`. `R`: `(B, 3, 3)` -> `(B, 3)`."""
    check_shape(R, ("B", 3, 3), "R")
    trace = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cos = ((trace - 1) / 2).clamp(-1.0, 1.0)
    vee = torch.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], dim=-1)
    # atan2 keeps full precision at both ends, where acos(cos) loses half the digits.
    theta = torch.atan2(vee.norm(dim=-1) / 2, cos)
    small = theta < _SMALL_ANGLE
    near_pi = theta > math.pi - 1e-3
    # Regular case: w = theta / (2 sin theta) * vee(R - R^T); Taylor near zero.
    sin = theta.sin()
    factor = torch.where(small, 0.5 + theta**2 / 12, theta / (2 * sin.clamp(min=1e-12)))
    w = factor[:, None] * vee
    if near_pi.any():
        # Near pi, sin(theta) ~ 0 loses the axis; use the symmetric part instead:
        # (R + R^T) / 2 - cos(theta) I = (1 - cos(theta)) n n^T, whose largest column is ~ n.
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        B = ((R + R.transpose(1, 2)) / 2 - cos[:, None, None] * eye) / (1 - cos[:, None, None]).clamp(min=1e-12)
        diag = torch.diagonal(B, dim1=1, dim2=2).clamp(min=0)
        idx = diag.argmax(-1)
        col = B[torch.arange(R.shape[0]), :, idx]  # (B, 3): n * n[idx]
        n = col / col.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        # Fix the sign with the (small) antisymmetric part.
        sign = torch.where((n * vee).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
        w = torch.where(near_pi[:, None], n * sign[:, None] * theta[:, None], w)
    return w
