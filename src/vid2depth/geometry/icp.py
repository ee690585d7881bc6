"""Batched rigid ICP between organized point clouds, in pure PyTorch.

`icp(P, Q, K)` finds the rigid correction `T'` that aligns cloud `P` (already moved into `Q`'s
camera frame by the predicted ego-motion) to cloud `Q`, and the per-point residuals left after it.
It replaces the release's CPU-only C++ op built on PCL: it runs batched on any device, in at least
float32 (also under autocast), with no compiled extension.

Per iteration, with `T'` the correction so far and `p = T' P`:

1. **Correspondences.** `"projective"` (default): project `p` into `Q`'s image with `K`, round to
   the nearest pixel and take `Q`'s point there; O(N) with one gather, natural for organized
   clouds. `"nearest"`: the exact nearest neighbour of `p` among `Q`'s valid points (a scipy
   kd-tree on the CPU per batch element, built once per call; the points travel to the CPU each
   iteration, so it is far slower and there for comparison with the release).
2. **Rejection** of a pair when: either point is invalid (non-finite, `Q`'s depth `z <= 0`, or
   `valid_p` False); `p` is behind `Q`'s camera or rounds to a pixel outside the image
   (projective); `|q - p| > max_relative_distance * z_q`, a threshold relative to `q`'s depth so
   that it does not depend on the unknown scale of monocular depth (and rejects most occlusion
   boundaries, where depths jump); and, for point-to-plane, when either normal is invalid or
   they are more than `max_normal_angle_deg` apart (orientation-free, `|n_p . n_q|`).
3. **Solve.** `"point_to_plane"` (the paper's text): the linearised least squares
   `min sum ((R p + t - q) . n_q)^2` with `R ~ I + [w]x`, i.e. the 6x6 normal equations in
   `(t, w)`, with Levenberg damping of `1e-4` times their mean diagonal that keeps planar
   (rank-deficient) scenes finite, the update applied exactly through `so3_exp(w)`. `"point_to_point"` (the release):
   closed-form Kabsch via a batched 3x3 SVD, with the reflection guarded and a translation-only
   update where the matched points are (nearly) collinear. Fewer than `MIN_PAIRS` pairs, a failed
   factorisation or a non-finite update give the identity update.
4. **Early stop.** An element whose update moves less than `tolerance` (translation in units of
   the mean depth of `Q`, rotation in radians) is converged and frozen; the loop ends when all
   are. Freezing keeps batch elements independent: each aligns exactly as it would alone.

Both clouds are divided by the mean valid depth of `Q` before solving (so damping, tolerance and
conditioning do not depend on the depth scale) and the results scaled back. Normals (of `Q` for
the metric, of both for the angle test) follow `vid2depth.geometry.normals.estimate_normals`
exactly (a test pins them equal), computed in this module's faster layout. With
`min_solve_points`, the iterations use a regular subsample of `P` (against all of `Q`); the
final correspondences and residuals always cover every point.

Point-to-point with projective pairs corrects mostly along lines of sight: it converges from near
the solution, but from farther, or on coarse grids (where half a pixel on a road seen at a
grazing angle is a large depth step), it settles on a biased `T'`. The release's point-to-point
used nearest neighbours; point-to-plane is the natural partner of projective association.

Speed (CPU): points are stored components-first `(B, 3, N)` so that every per-point quantity is
a contiguous `(B, N)` plane; validity is a float flag, never a boolean tensor (whose ops are an
order of magnitude slower); one gather per iteration fetches `q` and `n_q` from a table; large
work buffers are allocated once per call and reused by every iteration.

Residuals (zero where unmatched), for the final `T'` and correspondences re-associated with it:
- point-to-point: `r = q - T' P`, as in the release.
- point-to-plane: `r = ((q - p) . n_q) * sign(n_q . p_hat) * p_hat` with `p = T' P` and
  `p_hat = p / |p|`: the point-to-plane distance, pointing along the line of sight in the
  direction that reduces it. The plain vector `((q - p) . n) n` is the gradient of the metric,
  but the 3D loss takes its L1 norm, whose gradient `sign(r)` weighs every component alike: for a
  road with `n ~ (0, -1, eps)` the depth gradient `sign(r) . ray` is then dominated by the sign of
  the tiny `eps` times `ray_z = 1`, i.e. noise. Depth can only move a point along its line of
  sight, so the residual is put there, where every component's sign agrees with the correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from vid2depth.geometry.camera import MIN_DEPTH
from vid2depth.geometry.normals import normals_components_first
from vid2depth.geometry.pose import mat_to_pose_vec, so3_exp
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape

METRICS = ("point_to_plane", "point_to_point")
CORRESPONDENCES = ("projective", "nearest")

MIN_PAIRS = 6
"""Below this many valid pairs an iteration does not move (6 unknowns in the rigid update)."""

DAMPING = 1e-4
"""Levenberg damping of the point-to-plane normal equations, relative to their mean diagonal."""

_MAX_COORDINATE = 1e6
"""Points farther than this (in units of Q's mean depth) are treated as invalid, so no product
in the solver can overflow float32."""

_COLLINEAR = 1e-6
"""Kabsch: if the second singular value of the cross-covariance is below this times the first,
the rotation about the points' line is undetermined and only the translation is updated."""


@dataclass(frozen=True)
class IcpResult:
    """The output of `icp`, in the units and frame of `Q`."""

    transform: torch.Tensor
    """`(B, 4, 4)` the correction `T'`: `T' P` aligns with `Q`."""
    transform_vec: torch.Tensor
    """`(B, 6)` `T'` as `(tx, ty, tz, rx, ry, rz)` with `R = Rx Ry Rz`; zero iff `T' = I`."""
    residual: torch.Tensor
    """`(B, H, W, 3)` per point of `P` (see the module docstring), zero where unmatched."""
    matched: torch.Tensor
    """`(B, H, W)` bool, the points of `P` that have a correspondence after the last iteration."""
    iterations_run: int
    """Solver iterations performed (at most `iterations`; fewer after an early stop)."""


@float32_island
def icp(
    points_p: torch.Tensor,
    points_q: torch.Tensor,
    K: torch.Tensor,
    metric: str = "point_to_plane",
    correspondence: str = "projective",
    iterations: int = 10,
    *,
    valid_p: torch.Tensor | None = None,
    max_relative_distance: float | None = 0.25,
    max_normal_angle_deg: float = 45.0,
    tolerance: float = 1e-5,
    min_solve_points: int | None = None,
) -> IcpResult:
    """Rigidly align organized cloud `P` to organized cloud `Q` (see the module docstring).

    Args:
        points_p: `(B, H, W, 3)` cloud `P`, already expressed in `Q`'s camera frame (for the 3D
            loss: frame j's cloud moved by the ego-motion `T_i_j`).
        points_q: `(B, H, W, 3)` cloud `Q` in its own camera frame (frame i's cloud).
        K: `(B, 3, 3)` intrinsics of `Q`'s image (used by projective association).
        metric: `"point_to_plane"` or `"point_to_point"`.
        correspondence: `"projective"` or `"nearest"`.
        iterations: the most solver iterations, >= 1.
        valid_p: optional `(B, H, W)` bool, extra validity of `P`'s points (e.g. positive depth in
            their own frame, which is no longer visible once moved).
        max_relative_distance: reject pairs with `|q - p| > max_relative_distance * z_q`; None
            keeps every distance (as PCL's default, which the release used).
        max_normal_angle_deg: point-to-plane only: reject pairs whose normals are farther apart.
        tolerance: early-stop threshold on the update (0 runs all iterations).
        min_solve_points: None solves on every point of P. Otherwise the iterations use a
            regular subsample of P that keeps at least this many points (every s-th row and
            column, `s = floor(sqrt(H W / min_solve_points))`), against all of Q; the final
            correspondences and residuals still cover every point.
    Returns:
        IcpResult, computed without gradients.
    """
    dims = check_shape(points_p, ("B", "H", "W", 3), "points_p")
    check_shape(points_q, ("B", "H", "W", 3), "points_q", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    if valid_p is not None:
        check_shape(valid_p, ("B", "H", "W"), "valid_p", dims)
        if valid_p.dtype != torch.bool:
            raise ValueError(f"valid_p must be a bool tensor, got {valid_p.dtype}")
    if metric not in METRICS:
        raise ValueError(f"ICP metric must be one of {METRICS}, got {metric!r}")
    if correspondence not in CORRESPONDENCES:
        raise ValueError(f"ICP correspondence must be one of {CORRESPONDENCES}, got {correspondence!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"ICP iterations must be an int >= 1, got {iterations!r}")
    if max_relative_distance is not None and not max_relative_distance > 0:
        raise ValueError(f"max_relative_distance must be > 0 or None, got {max_relative_distance}")
    if not 0 < max_normal_angle_deg <= 90:
        raise ValueError(f"max_normal_angle_deg must be in (0, 90], got {max_normal_angle_deg}")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    if min_solve_points is not None and (isinstance(min_solve_points, bool) or min_solve_points < MIN_PAIRS):
        raise ValueError(f"min_solve_points must be None or an int >= {MIN_PAIRS}, got {min_solve_points!r}")

    with torch.no_grad():
        return _icp(
            points_p,
            points_q,
            K,
            metric=metric,
            correspondence=correspondence,
            iterations=iterations,
            valid_p=valid_p,
            max_relative_distance=max_relative_distance,
            min_normal_cos=math.cos(math.radians(max_normal_angle_deg)),
            tolerance=tolerance,
            min_solve_points=min_solve_points,
        )


def _icp(
    points_p: torch.Tensor,
    points_q: torch.Tensor,
    K: torch.Tensor,
    *,
    metric: str,
    correspondence: str,
    iterations: int,
    valid_p: torch.Tensor | None,
    max_relative_distance: float | None,
    min_normal_cos: float,
    tolerance: float,
    min_solve_points: int | None,
) -> IcpResult:
    B, H, W, _ = points_p.shape
    N = H * W
    device = points_p.device
    dtype = torch.float64 if torch.float64 in (points_p.dtype, points_q.dtype) else torch.float32
    plane = metric == "point_to_plane"

    # Components first, (B, 3, N): every per-point quantity below is then a contiguous (B, N)
    # array, and elementwise work on those is several times faster than on (B, N, 3) slices.
    # Validity is kept as float flags in {0, 1} throughout: boolean tensor ops (where, all,
    # isfinite) are an order of magnitude slower than float arithmetic on the CPU.
    # Always fresh copies (a permuted input can already be contiguous this way): edited in place.
    P = torch.empty(B, 3, N, dtype=dtype, device=device).copy_(points_p.detach().reshape(B, N, 3).transpose(1, 2))
    Q = torch.empty(B, 3, N, dtype=dtype, device=device).copy_(points_q.detach().reshape(B, N, 3).transpose(1, 2))
    norm2_p, norm2_q = _squared_norm(P), _squared_norm(Q)  # inf or NaN where not finite
    q_ok = _below(norm2_q, math.inf) * _above(Q[:, 2], 0.0)  # finite with z > 0
    # Scale: the mean valid depth of Q (1 where Q has none).
    count_q = q_ok.sum(-1)
    depth_sum = (Q[:, 2].nan_to_num(0.0, 0.0, 0.0) * q_ok).sum(-1)
    scale = torch.where(count_q > 0, depth_sum / count_q.clamp(min=1), 1).clamp(min=1e-30)  # (B,)
    bound2 = ((_MAX_COORDINATE * scale) ** 2)[:, None]
    p_ok = torch.lt(norm2_p, bound2, out=norm2_p)  # also 0 where non-finite (NaN fails <)
    q_ok = q_ok * torch.lt(norm2_q, bound2, out=norm2_q)
    if valid_p is not None:
        p_ok = p_ok * valid_p.reshape(B, N).to(device=device, dtype=dtype)
    # Invalid points become 0 (z = 0: no normal, never matched), valid ones are divided by the scale.
    P.nan_to_num_(0.0, 0.0, 0.0).mul_((p_ok / scale[:, None])[:, None])
    Q.nan_to_num_(0.0, 0.0, 0.0).mul_((q_ok / scale[:, None])[:, None])

    # One gather table, a row per channel (q, then n_q) and a column per point of the batch.
    table = Q.new_empty(6 if plane else 3, B, N)
    normals_p = None
    if plane:
        normals_q, normals_q_ok = normals_components_first(Q.view(B, 3, H, W))
        normals_p, normals_p_ok = normals_components_first(P.view(B, 3, H, W))
        normals_p = normals_p.view(B, 3, N)
        q_ok = q_ok * normals_q_ok.view(B, N)
        p_ok = p_ok * normals_p_ok.view(B, N)
        table[3:].copy_(normals_q.view(B, 3, N).transpose(0, 1))
    torch.mul(Q, q_ok[:, None], out=table[:3].transpose(0, 1))
    table[2].add_(q_ok).sub_(1)  # an invalid Q point gets z = -1, which `_Matcher` rejects
    table = table.view(-1, B * N)
    p_bad = 1 - p_ok  # (B, N), 1 where P's point is invalid

    if correspondence == "projective":
        # K may live elsewhere than the clouds (e.g. on the CPU next to CUDA clouds).
        K_compute = K.detach().to(device, dtype)

        def association(num_points: int) -> _ProjectiveAssociation | _NearestAssociation:
            return _ProjectiveAssociation(K_compute, H, W, num_points)
    else:
        nearest = _NearestAssociation(Q, q_ok)

        def association(num_points: int) -> _ProjectiveAssociation | _NearestAssociation:
            return nearest

    def matcher(stride: int) -> _Matcher:
        """A matcher over every `stride`-th row and column of P (Q is always used in full)."""
        if stride == 1:
            P_s, p_bad_s, normals_p_s = P, p_bad, normals_p
        else:
            def grid(x: torch.Tensor) -> torch.Tensor:  # (B, C, H W) -> (B, C, ceil(H/s) ceil(W/s))
                return x.view(B, x.shape[1], H, W)[:, :, ::stride, ::stride].reshape(B, x.shape[1], -1)

            P_s = grid(P)
            p_bad_s = grid(p_bad[:, None])[:, 0]
            normals_p_s = None if normals_p is None else grid(normals_p)
        return _Matcher(
            P_s, table, p_bad_s, association(P_s.shape[-1]), normals_p_s, max_relative_distance, min_normal_cos
        )

    stride = 1 if min_solve_points is None else max(1, math.isqrt(N // min_solve_points))
    match = matcher(stride)

    R = torch.eye(3, dtype=dtype, device=device).repeat(B, 1, 1)
    t = torch.zeros(B, 3, dtype=dtype, device=device)
    done = torch.zeros(B, dtype=torch.bool, device=device)
    eye = torch.eye(3, dtype=dtype, device=device)
    # On an accelerator, reading `done` back stalls the queue: look only every few iterations.
    check_every = 1 if device.type == "cpu" else 4
    iterations_run = 0
    system = P.new_empty(B, 7, match.P.shape[-1])  # work buffer of the solver's per-point rows
    for iteration in range(iterations):
        p, d, n, weight = match(R, t)
        if plane:
            dR, dt = _point_to_plane_step(p, d, n, weight, system)
        else:
            dR, dt = _point_to_point_step(p, d, weight, system)
        dR = torch.where(done[:, None, None], eye, dR)
        dt = torch.where(done[:, None], 0, dt)
        R = dR @ R
        t = (dR @ t[..., None])[..., 0] + dt
        step = torch.maximum(dt.norm(dim=-1), (dR - eye).flatten(1).norm(dim=-1) / math.sqrt(2))
        done |= step <= tolerance
        iterations_run = iteration + 1
        if iterations_run % check_every == 0 and bool(done.all()):
            break

    p, d, n, weight = (match if stride == 1 else matcher(1))(R, t)
    residual = torch.empty(B, N, 3, dtype=dtype, device=device)  # written through its (B, 3, N) view
    factor = weight * scale[:, None]  # (B, N): zero where unmatched, back to the input's units
    if plane:
        # r = ((q - p) . n) sign(n . p) p / |p|, as one factor per point times p.
        (dx, dy, dz), (nx, ny, nz), (px, py, pz) = d.unbind(1), n.unbind(1), p.unbind(1)
        distance = torch.mul(dx, nx).addcmul_(dy, ny).addcmul_(dz, nz)
        toward = torch.mul(nx, px).addcmul_(ny, py).addcmul_(nz, pz).sign_()
        factor.mul_(distance).mul_(toward).div_(_squared_norm(p).sqrt_().clamp_(min=1e-12))
        torch.mul(p, factor[:, None], out=residual.transpose(1, 2))
    else:
        torch.mul(d, factor[:, None], out=residual.transpose(1, 2))

    transform = torch.zeros(B, 4, 4, dtype=dtype, device=device)
    transform[:, :3, :3] = R
    transform[:, :3, 3] = t * scale[:, None]
    transform[:, 3, 3] = 1
    return IcpResult(
        transform=transform,
        transform_vec=mat_to_pose_vec(transform),
        residual=residual.view(B, H, W, 3),
        matched=(weight > 0).view(B, H, W),
        iterations_run=iterations_run,
    )


def _squared_norm(points: torch.Tensor) -> torch.Tensor:
    """`(B, 3, ...)` -> `(B, ...)` squared norms (inf or NaN where a coordinate is not finite)."""
    x, y, z = points.unbind(1)
    return torch.mul(x, x).addcmul_(y, y).addcmul_(z, z)


def _above(x: torch.Tensor, threshold: float) -> torch.Tensor:
    """`x > threshold` as a float flag in {0, 1} (False for NaN), without a boolean tensor."""
    return torch.gt(x, threshold, out=torch.empty_like(x))


def _below(x: torch.Tensor, threshold: float) -> torch.Tensor:
    """`x < threshold` as a float flag in {0, 1} (False for NaN), without a boolean tensor."""
    return torch.lt(x, threshold, out=torch.empty_like(x))


class _ProjectiveAssociation:
    """Table columns of the pixels of Q's image that moved points project to (nearest pixel)."""

    def __init__(self, K: torch.Tensor, height: int, width: int, num_points: int) -> None:
        B, N = K.shape[0], num_points
        self.K = K
        self.width = width
        self.height = height
        self.offsets = (torch.arange(B, device=K.device, dtype=torch.int32) * (height * width))[:, None]
        # Work buffers reused every iteration (fresh large tensors cost page faults each time).
        self.homogeneous = K.new_empty(B, 3, N)
        self.pixel = K.new_empty(B, 2, N)
        self.clamped = K.new_empty(B, 2, N)
        self.columns = torch.empty(B, N, dtype=torch.int32, device=K.device)
        self.score = K.new_empty(B, N)
        self.scratch = K.new_empty(B, N)

    def __call__(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For moved points `p (B, 3, N)`: table columns `(B, N)` int32 and a score `(B, N)`,
        <= 0 where `p` is in front of the camera and rounds to a pixel inside the image."""
        homogeneous = torch.bmm(self.K, p, out=self.homogeneous)  # (B, 3, N): (z u, z v, z)
        z = homogeneous[:, 2]
        depth = torch.clamp(z, min=MIN_DEPTH, out=self.scratch)
        pixel = torch.div(homogeneous[:, :2], depth[:, None], out=self.pixel).round_()  # (u, v)
        clamped = self.clamped
        torch.clamp(pixel[:, 0], 0, self.width - 1, out=clamped[:, 0])
        torch.clamp(pixel[:, 1], 0, self.height - 1, out=clamped[:, 1])
        columns = torch.add(clamped[:, 0], clamped[:, 1], alpha=self.width, out=self.scratch)  # v W + u
        self.columns.copy_(columns).add_(self.offsets)
        # At least one pixel from its clamped copy means outside the image; z <= MIN_DEPTH, behind.
        outside = torch.sum(pixel.sub_(clamped).abs_(), dim=1, out=self.score).sub_(0.5)
        behind = torch.mul(z, -1, out=self.scratch).add_(MIN_DEPTH)
        return self.columns, torch.maximum(outside, behind, out=self.score)


class _NearestAssociation:
    """Table columns of the exact nearest valid Q point (scipy kd-tree per batch element)."""

    def __init__(self, Q: torch.Tensor, q_ok: torch.Tensor) -> None:
        B, _, N = Q.shape
        self.device = Q.device
        q_cpu = Q.transpose(1, 2).cpu().double().numpy()
        ok_cpu = q_ok.cpu().numpy()
        self.num_q = N
        # Each element's tree holds only its valid points; `columns` maps tree index -> table column.
        self.trees: list[tuple[cKDTree, np.ndarray] | None] = []
        for b in range(B):
            columns = np.flatnonzero(ok_cpu[b])
            self.trees.append((cKDTree(q_cpu[b, columns]), columns + b * N) if columns.size else None)

    def __call__(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For moved points `p (B, 3, N)`: table columns `(B, N)` and a score, 0 everywhere."""
        B, _, N = p.shape
        p_cpu = p.transpose(1, 2).cpu().double().numpy()
        # Elements without valid Q points point at their own first column, which is invalid.
        columns = np.repeat(np.arange(B, dtype=np.int64)[:, None] * self.num_q, N, axis=1)
        for b, tree in enumerate(self.trees):
            if tree is not None:
                _, index = tree[0].query(p_cpu[b], workers=-1)
                columns[b] = tree[1][index]
        return torch.from_numpy(columns).to(self.device), p.new_zeros(B, N)


class _Matcher:
    """Move P, associate, gather and reject: the shared first half of every ICP iteration."""

    def __init__(
        self,
        P: torch.Tensor,
        table: torch.Tensor,
        p_bad: torch.Tensor,
        associate: _ProjectiveAssociation | _NearestAssociation,
        normals_p: torch.Tensor | None,
        max_relative_distance: float | None,
        min_normal_cos: float,
    ) -> None:
        self.P, self.table, self.p_bad, self.associate = P, table, p_bad, associate
        self.normals_p = normals_p
        self.ratio2 = None if max_relative_distance is None else max_relative_distance**2
        self.min_normal_cos = min_normal_cos
        # Work buffers reused every iteration (fresh large tensors cost page faults each time).
        self.p = torch.empty_like(P)
        self.d = torch.empty_like(P)
        self.gathered = table.new_empty(table.shape[0], P.shape[0] * P.shape[-1])
        self.score = torch.empty_like(p_bad)
        self.scratch = torch.empty_like(p_bad)
        self.weight = torch.empty_like(p_bad)
        self.normals_p_moved = None if normals_p is None else torch.empty_like(normals_p)

    def __call__(
        self, R: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        """For `p = R P + t`: `p`, `d = q - p` `(B, 3, N)`, `n_q (B, 3, N)|None`, weight `(B, N)` in {0, 1}.

        The returned tensors are work buffers, overwritten by the next call.
        """
        B, _, N = self.P.shape
        p = torch.baddbmm(t[..., None], R, self.P, out=self.p)  # (B, 3, N)
        columns, score = self.associate(p)
        gathered = torch.index_select(self.table, 1, columns.view(-1), out=self.gathered).view(-1, B, N)
        q = gathered[:3].transpose(0, 1)  # (B, 3, N) view
        d = torch.sub(q, p, out=self.d)
        # A pair is kept where every score is <= 0 (scores avoid slow boolean tensors).
        score = torch.maximum(score, self.p_bad, out=self.score)
        scratch = self.scratch
        score = torch.maximum(score, torch.neg(gathered[2], out=scratch), out=score)  # Q invalid: z = -1
        if self.ratio2 is not None:
            (dx, dy, dz), q_z = d.unbind(1), gathered[2]
            excess = torch.mul(dx, dx, out=scratch).addcmul_(dy, dy).addcmul_(dz, dz)
            score = torch.maximum(score, excess.addcmul_(q_z, q_z, value=-self.ratio2), out=score)
        n = None
        if self.normals_p is not None:
            n = gathered[3:].transpose(0, 1)
            (ax, ay, az) = torch.bmm(R, self.normals_p, out=self.normals_p_moved).unbind(1)
            (bx, by, bz) = n.unbind(1)
            cos = torch.mul(ax, bx, out=scratch).addcmul_(ay, by).addcmul_(az, bz).abs_()
            score = torch.maximum(score, cos.neg_().add_(self.min_normal_cos), out=score)
        torch.le(score, 0, out=self.weight)
        return p, d, n, self.weight


def _point_to_plane_step(
    p: torch.Tensor, d: torch.Tensor, n: torch.Tensor, weight: torch.Tensor, system: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One damped Gauss-Newton step: `(dR (B, 3, 3), dt (B, 3))` bringing `dR p + dt` to the planes.

    Rows of the linear system in `x = (t, w)`: `[n, p x n] . x = n . (q - p)`, with `d = q - p`,
    built in the work buffer `system (B, 7, N)`.
    """
    n_w = torch.mul(n, weight[:, None], out=system[:, :3])  # weighting n masks every row
    (px, py, pz), (nx, ny, nz), (dx, dy, dz) = p.unbind(1), n_w.unbind(1), d.unbind(1)
    torch.mul(py, nz, out=system[:, 3]).addcmul_(pz, ny, value=-1)  # p x n
    torch.mul(pz, nx, out=system[:, 4]).addcmul_(px, nz, value=-1)
    torch.mul(px, ny, out=system[:, 5]).addcmul_(py, nx, value=-1)
    torch.mul(dx, nx, out=system[:, 6]).addcmul_(dy, ny).addcmul_(dz, nz)  # n . (q - p)
    normal = system @ system.transpose(1, 2)  # (B, 7, 7): [A^T A, A^T b; ., .]
    AtA, Atb = normal[:, :6, :6], normal[:, :6, 6:]
    eye6 = torch.eye(6, dtype=p.dtype, device=p.device)
    damping = DAMPING * torch.diagonal(AtA, dim1=1, dim2=2).mean(-1).clamp(min=1e-12)
    L, info = torch.linalg.cholesky_ex(AtA + damping[:, None, None] * eye6)
    x = torch.cholesky_solve(Atb, L)[..., 0]  # (B, 6) = (t, w)
    usable = (info == 0) & (weight.sum(-1) >= MIN_PAIRS) & torch.isfinite(x).all(-1)
    x = torch.where(usable[:, None], x, 0)
    return so3_exp(x[:, 3:]), x[:, :3]


def _point_to_point_step(
    p: torch.Tensor, d: torch.Tensor, weight: torch.Tensor, system: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form Kabsch: the rigid `(dR (B, 3, 3), dt (B, 3))` minimising `sum |dR p + dt - q|^2`.

    `system (B, 7, N)` is a work buffer for the weighted `[p, q - p, 1]`.
    """
    torch.mul(p, weight[:, None], out=system[:, :3])
    torch.mul(d, weight[:, None], out=system[:, 3:6])
    system[:, 6].copy_(weight)
    moments = system @ system.transpose(1, 2)  # (B, 7, 7)
    count = moments[:, 6, 6]
    sum_p, sum_d = moments[:, :3, 6], moments[:, 3:6, 6]
    mean_p = sum_p / count.clamp(min=1)[:, None]
    mean_q = mean_p + sum_d / count.clamp(min=1)[:, None]
    # Cross-covariance sum (p - mean_p)(q - mean_q)^T with q = p + d, from the raw moments.
    cov = moments[:, :3, :3] + moments[:, :3, 3:6] - sum_p[:, :, None] * mean_q[:, None, :]
    # On CUDA torch.linalg.svd synchronises with the host (it checks convergence), once per
    # iteration; point-to-plane, the default, has no such sync (cholesky_ex does not check).
    U, S, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(1, 2)
    # Reflection guard: flip the axis of the smallest singular value when det(V U^T) < 0.
    sign = torch.where(torch.linalg.det(V @ U.transpose(1, 2)) < 0, -1.0, 1.0).to(p.dtype)
    D = torch.diag_embed(torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], dim=-1))
    dR = V @ D @ U.transpose(1, 2)
    eye = torch.eye(3, dtype=p.dtype, device=p.device)
    rotation_known = (S[:, 1] > _COLLINEAR * S[:, 0]) & torch.isfinite(dR).flatten(1).all(-1)
    dR = torch.where(rotation_known[:, None, None], dR, eye)
    dt = mean_q - (dR @ mean_p[..., None])[..., 0]
    usable = (count >= MIN_PAIRS) & torch.isfinite(dt).all(-1)
    return torch.where(usable[:, None, None], dR, eye), torch.where(usable[:, None], dt, 0)
