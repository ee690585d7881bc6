"""The 3D point-cloud alignment loss with the paper's approximate gradients.

For an adjacent pair, frame j's cloud `P` is moved into frame i by the predicted ego-motion
`T_i_j` and aligned to frame i's cloud `Q` by ICP (`vid2depth.geometry.icp`), which returns the
correction `T'` (so `T' T_i_j` is ICP's better estimate of the ego-motion) and the residuals `r`
left after it. The loss is the paper's eq. (5), with the release's reductions,

    L_3D = mean |T'| + mean |r|,

where `|T'|` is the L1 norm of `T'` as the 6-vector `(tx, ty, tz, rx, ry, rz)`: it is zero
exactly when `T' = I` and, for the small corrections ICP makes, its rotation part equals the
off-diagonal entries of `R' - I` to first order, so it stands for the paper's `|T' - I|_1`.

ICP is not differentiable, so `approximate_icp` is a `torch.autograd.Function` with the paper's
hand-made backward (its "approximate backpropagation"):

- `dL/dP = -dL/dr`: `r` points from a moved point of `P` to where it should be, so a descent step
  on `P` (and through it on frame j's depth) moves the point along `r`, toward its match. Both are
  read in frame i, whereas `P` lives in frame j; the rotation between adjacent frames is small,
  and the release ignored it too.
- `dL/d ego-motion = -dL/dT'`: a descent step moves the 6-vector toward `T'`, i.e. toward the
  corrected ego-motion `T' T_i_j` (to first order in the correction).
- nothing to `Q` (frame i's cloud) nor to the intrinsics.

So with `L = mean |T'| + mean |r|` a descent step is `ego += lr * sign(T') / (6 B)` and
`P += lr * sign(r) / (3 B H W)`; `tests/losses/test_icp_loss.py` pins that one such step reduces
both the ego-motion error and the depth error.
"""

from __future__ import annotations

import torch

from vid2depth.geometry.camera import transform_points
from vid2depth.geometry.icp import icp
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape


SOLVE_POINTS = 12_000
"""ICP's iterations run on a regular subsample of P with at least this many points (at 128x416
every 2nd row and column, 13k of 53k points; smaller scales use every point). On the benchmark's
street scene this cuts the time per pair by a third to a half and moves T' by 1% of its size
(3.6e-4 against 0.035); the residuals always cover every point."""


class _ApproximateIcp(torch.autograd.Function):
    """`(P, ego-motion, Q, K) -> (T' (B, 6), r (B, H, W, 3))` with the paper's approximate gradients."""

    @staticmethod
    def forward(ctx, points_tgt, egomotion_vec, points_src, K, metric, correspondence, iterations, valid_tgt):
        ctx.dtypes = (points_tgt.dtype, egomotion_vec.dtype)
        # approximate_icp is a float32 island: the inputs are float32 or float64 here.
        P = points_tgt.detach()
        T_i_j = pose_vec_to_mat(egomotion_vec.detach().to(P.dtype))
        # Positive depth in frame j is what makes P's point valid; once moved it is invisible.
        valid_p = P[..., 2] > 0
        if valid_tgt is not None:
            valid_p = valid_p & valid_tgt
        result = icp(
            transform_points(T_i_j, P),
            points_src.detach(),
            K.detach(),
            metric=metric,
            correspondence=correspondence,
            iterations=iterations,
            valid_p=valid_p,
            min_solve_points=SOLVE_POINTS,
        )
        return result.transform_vec.to(egomotion_vec.dtype), result.residual.to(points_tgt.dtype)

    @staticmethod
    def backward(ctx, grad_transform, grad_residual):
        points_dtype, egomotion_dtype = ctx.dtypes
        grad_points = None if grad_residual is None else -grad_residual.to(points_dtype)
        grad_egomotion = None if grad_transform is None else -grad_transform.to(egomotion_dtype)
        return grad_points, grad_egomotion, None, None, None, None, None, None


@float32_island
def approximate_icp(
    points_tgt: torch.Tensor,
    egomotion_vec: torch.Tensor,
    points_src: torch.Tensor,
    K: torch.Tensor,
    metric: str = "point_to_plane",
    correspondence: str = "projective",
    iterations: int = 10,
    valid_tgt: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """ICP's correction and residuals, differentiable through the paper's approximate gradients.

    Args:
        points_tgt: `(B, H, W, 3)` cloud `P` of frame j in its own frame (carries the gradient
            to frame j's depth).
        egomotion_vec: `(B, 6)` pose vector of `T_i_j`, which maps frame-j points into frame i
            (carries the gradient to the ego-motion network).
        points_src: `(B, H, W, 3)` cloud `Q` of frame i (receives no gradient).
        K: `(B, 3, 3)` intrinsics of this scale (receives no gradient).
        metric, correspondence, iterations: see `vid2depth.geometry.icp.icp`.
        valid_tgt: optional `(B, H, W)` bool: points of `P` that may take part (e.g. not on a
            moving object); the others get no correspondence, so zero residual and gradient.
    Returns:
        transform `(B, 6)`: `T'` as a pose vector; residual `(B, H, W, 3)`, zero where unmatched.
    """
    dims = check_shape(points_tgt, ("B", "H", "W", 3), "points_tgt")
    check_shape(egomotion_vec, ("B", 6), "egomotion_vec", dims)
    check_shape(points_src, ("B", "H", "W", 3), "points_src", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    if valid_tgt is not None:
        check_shape(valid_tgt, ("B", "H", "W"), "valid_tgt", dims)
    return _ApproximateIcp.apply(
        points_tgt, egomotion_vec, points_src, K, metric, correspondence, iterations, valid_tgt
    )


def icp_loss(
    points_tgt: torch.Tensor,
    egomotion_vec: torch.Tensor,
    points_src: torch.Tensor,
    K: torch.Tensor,
    metric: str = "point_to_plane",
    correspondence: str = "projective",
    iterations: int = 10,
    valid_tgt: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The 3D loss of one ordered pair at one scale, as the release reduced it.

    Arguments as `approximate_icp`. The caller applies `1 / 2^s` and the ICP weight.

    Returns:
        transform_loss: scalar, `mean |T'|` over the `B x 6` entries of the correction.
        residual_loss: scalar, `mean |r|` over all `B x H x W x 3` entries (zero where unmatched).
    """
    transform, residual = approximate_icp(
        points_tgt, egomotion_vec, points_src, K, metric, correspondence, iterations, valid_tgt
    )
    return transform.abs().mean(), residual.abs().mean()
