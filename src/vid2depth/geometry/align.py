"""Direct photometric alignment: the motion that best warps one frame onto another through a depth.

The classical method the ego-motion network stands in for. For a source frame, a target frame
and the target's depth, `align` finds the 6-vector `T_src_tgt` (`vid2depth.geometry.pose`'s
convention) that minimises the Huber of `inverse_warp(source, depth, T_src_tgt) - target` inside
the principled mask, by Gauss-Newton (iteratively reweighted least squares for the Huber, a little
Levenberg damping) coarse to fine over pooled, blurred copies of the frames, with a
central-difference Jacobian: two extra warps a step per free component (12 for all six), batched
into one call, at a level's small size.

A camera rotation moves the image whatever the depth, so the alignment measures a turn well even
through a poor depth map (on the synthetic bike ride, docs/findings.md, "Hand-held video": rotation error 0.60°
a frame from the network, 0.21° after alignment through the same network's depth, 0.03° through
the exact depth). `loss.refine_motion` uses it in training.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vid2depth.geometry.camera import scale_intrinsics
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape
from vid2depth.geometry.warp import inverse_warp

LEVELS = ((4, 3), (2, 1), (1, 1))
"""`(pool, blur)` per level, coarse to fine: the frames averaged over `pool x pool` pixels, then over a
`blur x blur` box (a wider basin at the coarse level: a bike ride's turn moves the 208-pixel-wide
image by about 9 pixels between frames 3 apart)."""
HUBER = 0.05
"""Residuals (intensity in [0, 1]) above this count linearly: occlusions and moving things."""
STEPS = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)
"""Central-difference steps of `(tx, ty, tz)` in the depth's units and `(rx, ry, rz)` in radians."""
DAMPING = 1e-3
"""Levenberg damping: the normal equations' diagonal times `1 + DAMPING`."""


def _level(image: torch.Tensor, pool: int, blur: int) -> torch.Tensor:
    if pool > 1:
        image = F.avg_pool2d(image, pool)
    if blur > 1:
        image = F.avg_pool2d(F.pad(image, (blur // 2,) * 4, mode="replicate"), blur, stride=1)
    return image


@float32_island
@torch.no_grad()
def align(
    source: torch.Tensor,
    target: torch.Tensor,
    depth: torch.Tensor,
    vec: torch.Tensor,
    K: torch.Tensor,
    iterations: int,
    levels: tuple[tuple[int, int], ...] = LEVELS,
    free: tuple[int, ...] = (0, 1, 2, 3, 4, 5),
) -> torch.Tensor:
    """The motion that best warps `source` onto `target`, started at `vec`.

    Args:
        source, target: `(B, C, H, W)` frames, intensities in [0, 1].
        depth: `(B, 1, H, W)` z-depth of the target view.
        vec: `(B, 6)` start, the pose vector of `T_src_tgt` (maps target-frame points into the
            source frame, as `inverse_warp` takes it).
        K: `(B, 3, 3)` intrinsics of the `H x W` frames.
        iterations: Gauss-Newton steps per level.
        levels: `(pool, blur)` per level, coarse to fine; `pool` must divide H and W.
        free: the components of `vec` that move (e.g. `(3, 4, 5)`: the rotation alone); the rest
            stay as given.
    Returns:
        `(B, 6)` the aligned pose vector (no gradient).
    """
    dims = check_shape(source, ("B", "C", "H", "W"), "source")
    check_shape(target, ("B", "C", "H", "W"), "target", dims)
    check_shape(depth, ("B", 1, "H", "W"), "depth", dims)
    check_shape(vec, ("B", 6), "vec", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    height, width = dims["H"], dims["W"]
    start, vec = vec, vec.clone()
    for pool, _ in levels:
        if height % pool or width % pool:
            raise ValueError(f"align: a level pooled {pool}x{pool} needs frames divisible by {pool}, got {height}x{width}")
    if not free or any(axis not in range(6) for axis in free):
        raise ValueError(f"free must name components 0-5 of the pose vector, got {free}")
    free = tuple(sorted(set(free)))
    steps = torch.tensor(STEPS, dtype=vec.dtype, device=vec.device)[list(free)]  # (F,)
    n = len(free)
    # The start and its 2 F central-difference neighbours go through one warp: (2 F + 1) B pairs.
    moves = torch.zeros(n, 6, dtype=vec.dtype, device=vec.device)
    moves[torch.arange(n), list(free)] = steps
    offsets = torch.cat([torch.zeros_like(moves[:1]), moves, -moves])  # (2 F + 1, 6)
    eye = torch.eye(n, dtype=vec.dtype, device=vec.device)
    index = torch.tensor(free, device=vec.device)
    for pool, blur in levels:
        src, tgt = _level(source, pool, blur), _level(target, pool, blur)
        dep = F.avg_pool2d(depth, pool) if pool > 1 else depth
        K_level = scale_intrinsics(K, src.shape[-2] / height, src.shape[-1] / width)

        copies = len(offsets)
        src_n, dep_n, K_n, tgt_n = (x.repeat(copies, *([1] * (x.dim() - 1))) for x in (src, dep, K_level, tgt))

        for _ in range(iterations):
            candidates = (vec[None] + offsets[:, None]).flatten(0, 1)  # (copies B, 6), offset-major
            warped, mask = inverse_warp(src_n, dep_n, pose_vec_to_mat(candidates), K_n)
            residuals = ((warped - tgt_n) * mask).flatten(1).unflatten(0, (copies, -1))  # (copies, B, C h w)
            r = residuals[0]
            J = ((residuals[1 : n + 1] - residuals[n + 1 :]) / (2 * steps[:, None, None])).permute(1, 2, 0)  # (B, C h w, F)
            weight = (HUBER / r.abs().clamp_min(HUBER)).clamp(max=1.0)  # the Huber's IRLS weights
            JtJ = torch.einsum("bni,bn,bnj->bij", J, weight, J)
            JtJ = JtJ + DAMPING * torch.diag_embed(torch.diagonal(JtJ, dim1=1, dim2=2)) + 1e-12 * eye
            delta = torch.linalg.solve(JtJ, -torch.einsum("bni,bn,bn->bi", J, weight, r))  # (B, F)
            vec = vec.index_add(1, index, delta)
    # Never worse than the start: where the finest level's Huber cost rose (or the solve broke
    # down), the start is kept.
    better = huber_cost(source, target, depth, vec, K) <= huber_cost(source, target, depth, start, K)
    return torch.where(better[:, None], vec, start)


def huber_cost(source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, vec: torch.Tensor,
               K: torch.Tensor) -> torch.Tensor:
    """`(B,)` the mean Huber of the warp's residual inside the principled mask, `align`'s objective
    at full resolution (non-finite where the motion is)."""
    warped, mask = inverse_warp(source, depth, pose_vec_to_mat(vec), K)
    r = ((warped - target) * mask).abs().flatten(1)
    cost = torch.where(r < HUBER, 0.5 * r * r, HUBER * (r - 0.5 * HUBER)).mean(dim=1)
    return torch.where(torch.isfinite(vec).all(dim=1), cost, torch.full_like(cost, float("inf")))
