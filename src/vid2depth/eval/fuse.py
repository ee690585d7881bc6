"""One fused, coloured point cloud of a whole video (issue #37).

Every `every`-th frame's depth is back-projected with the camera model (`point_cloud`) and moved
into the first camera's frame by its pose ``T_0_k``; the points of all frames are then merged into
one point per occupied voxel (mean position, mean colour) and capped at `max_points`.

Depth from a monocular model is known only up to one global scale, so the defaults that need a
length (the far cut, the voxel size) are fractions of the depths themselves, and a cloud fused from
depth and trajectory scaled by ``s`` is the cloud at scale 1 scaled by ``s``. `scale_aligned_distance`
compares such a cloud with a reference (the ground truth) after one fitted global scale.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize_scalar
from scipy.spatial import cKDTree

from vid2depth.eval.infer import point_cloud
from vid2depth.eval.visualize import write_ply
from vid2depth.geometry.camera import validate_intrinsics

DEFAULT_EVERY = 1
"""Every frame: consecutive frames mostly see the same surfaces, and the voxels average them; the
frames are merged one at a time, so memory grows with the occupied voxels, not with the frames."""
MAX_DEPTH_PERCENTILE = 95.0
"""Default far cut: points deeper than this percentile of the fused frames' valid depth are dropped,
so that the far background (few pixels spread over most of the volume, where monocular depth is
least accurate) does not dominate the cloud."""
VOXEL_FRACTION = 0.01
"""Default voxel edge: this fraction of the median valid depth (after the far cut). At the median
depth a voxel then spans a few pixels of a 416-wide frame with a 50-80 degree field of view, so it
merges what several frames see of one spot without blurring the surfaces at the scene's scale."""
DEFAULT_MAX_POINTS = 1_000_000
"""At most this many points (voxels) in the cloud: a PLY of 15 MB (15 bytes a point) that MeshLab and
Open3D open at once."""
SUBSAMPLE_SEED = 0
"""Seed of the random subsample to `max_points`, fixed so that the same inputs give the same cloud."""
KEY_BITS = 21
"""Bits of each axis's voxel index in the packed int64 key (3 x 21 = 63): indices within
``+-2^20`` voxels of the first camera, about 10^4 median depths at the default voxel."""
SCALE_SEARCH_FACTOR = 1.5
"""`scale_aligned_distance` searches the scale within this factor either way of its first guess."""


def fuse_point_cloud(
    depths: np.ndarray,
    images: np.ndarray,
    K: np.ndarray | torch.Tensor,
    trajectory: np.ndarray,
    every: int = DEFAULT_EVERY,
    voxel: float | None = None,
    max_depth: float | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse per-frame depth into one coloured point cloud in the first camera's frame.

    Args:
        depths: `(F, H, W)` z-depth (any global scale); non-finite or non-positive depth is invalid.
        images: `(F, H, W, 3)` uint8 RGB, the frames the depth belongs to.
        K: `(3, 3)` intrinsics at `H x W`.
        trajectory: `(F, 4, 4)` camera-to-first-camera poses ``T_0_k``: ``p_0 = T_0_k p_k`` (what
            `predict_trajectory` and `chain_trajectory` return; entry 0 is the identity). Poses
            camera-to-world ``T_world_cam`` work too: the cloud is then in world coordinates.
        every: fuse frames ``0, every, 2 every, ...``.
        voxel: voxel edge, in the depth's units; default `VOXEL_FRACTION` of the median depth.
        max_depth: drop points deeper than this in their own camera; default the
            `MAX_DEPTH_PERCENTILE` of the fused frames' valid depth.
        max_points: keep at most this many voxels, a random subsample with `SUBSAMPLE_SEED`.
    Returns:
        points `(N, 3)` float64, the mean of each occupied voxel in the first camera's frame, in
        the order of their voxel keys; colours `(N, 3)` uint8, the rounded mean colour of each.
    """
    depths = np.asarray(depths)
    images = np.asarray(images)
    trajectory = np.asarray(trajectory, dtype=np.float64)
    if depths.ndim != 3:
        raise ValueError(f"depths must have shape (F, H, W), got {depths.shape}")
    if images.shape != (*depths.shape, 3):
        raise ValueError(f"images must have shape (F, H, W, 3) = {(*depths.shape, 3)}, got {images.shape}")
    if images.dtype != np.uint8:
        raise ValueError(f"images must be uint8 RGB, got {images.dtype}")
    if trajectory.ndim != 3 or trajectory.shape[1:] != (4, 4):
        raise ValueError(f"trajectory must have shape (F, 4, 4), got {trajectory.shape}")
    if len(trajectory) != len(depths):
        raise ValueError(f"trajectory has {len(trajectory)} poses for {len(depths)} depth maps")
    if not np.isfinite(trajectory).all():
        raise ValueError("trajectory contains non-finite values")
    K = torch.as_tensor(K, dtype=torch.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {tuple(K.shape)}")
    validate_intrinsics(K, *depths.shape[1:])
    if int(every) != every or every < 1:
        raise ValueError(f"every must be an integer >= 1, got {every}")
    if voxel is not None and not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel must be > 0, got {voxel}")
    if max_depth is not None and not max_depth > 0:
        raise ValueError(f"max_depth must be > 0, got {max_depth}")
    if int(max_points) != max_points or max_points < 1:
        raise ValueError(f"max_points must be an integer >= 1, got {max_points}")

    frames = range(0, len(depths), int(every))
    fused = depths[:: int(every)]
    valid = np.isfinite(fused) & (fused > 0)
    if not valid.any():
        raise ValueError(f"no finite positive depth in the fused frames {list(frames)}")
    if max_depth is None:
        max_depth = float(np.percentile(fused[valid], MAX_DEPTH_PERCENTILE))
    if voxel is None:
        near = fused[valid & (fused <= max_depth)]
        if len(near) == 0:
            raise ValueError(f"no depth within max_depth={max_depth} in the fused frames {list(frames)}")
        voxel = VOXEL_FRACTION * float(np.median(near))

    # Voxel sums of each frame, merged at the end: (keys, [sum x, y, z, r, g, b], counts).
    partial = []
    for k in frames:
        points, colours = point_cloud(depths[k], images[k], K)  # (H*W, 3) each
        depth = depths[k].reshape(-1)
        keep = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
        points = points[keep] @ trajectory[k, :3, :3].T + trajectory[k, :3, 3]
        values = np.concatenate([points, colours[keep].astype(np.float64)], axis=1)  # (N, 6)
        partial.append(_sum_by_key(_voxel_keys(points, voxel), values, np.ones(len(values))))
    keys, sums, counts = _sum_by_key(*(np.concatenate(part) for part in zip(*partial)))
    if len(keys) > max_points:
        chosen = np.sort(np.random.default_rng(SUBSAMPLE_SEED).choice(len(keys), max_points, replace=False))
        sums, counts = sums[chosen], counts[chosen]
    means = sums / counts[:, None]
    return means[:, :3], np.rint(means[:, 3:]).astype(np.uint8)


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point `(N, 3)` naming its voxel: the three indices packed `KEY_BITS` each."""
    offset = 1 << (KEY_BITS - 1)
    index = np.floor(points / voxel).astype(np.int64) + offset  # (N, 3), all >= 0 when in range
    if len(index) and (index.min() < 0 or index.max() >= 1 << KEY_BITS):
        raise ValueError(
            f"voxel={voxel} is too small for the scene: points reach {np.abs(points).max():.6g} from the "
            f"first camera, more than 2^{KEY_BITS - 1} voxels"
        )
    return (index[:, 0] << (2 * KEY_BITS)) | (index[:, 1] << KEY_BITS) | index[:, 2]


def _sum_by_key(keys: np.ndarray, values: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum `values` `(N, D)` and `counts` `(N,)` over equal `keys` `(N,)` -> sorted unique keys `(M,)`,
    sums `(M, D)`, counts `(M,)`; sums of sums merge, so frames can be reduced one at a time."""
    unique, inverse = np.unique(keys, return_inverse=True)
    sums = np.stack([np.bincount(inverse, weights=column, minlength=len(unique)) for column in values.T], axis=1)
    return unique, sums, np.bincount(inverse, weights=counts, minlength=len(unique))


def write_fused_ply(path: str | Path, points: np.ndarray, colours: np.ndarray) -> None:
    """Write a fused cloud, points `(N, 3)` and colours `(N, 3)` uint8, as a binary PLY (`write_ply`)."""
    colours = np.asarray(colours)
    if colours.dtype != np.uint8:
        raise ValueError(f"colours must be uint8 RGB, got {colours.dtype}")
    write_ply(path, points, colours)


def scale_aligned_distance(points: np.ndarray, reference_points: np.ndarray) -> float:
    """Median distance from each point `(N, 3)` to its nearest reference point `(M, 3)`, after
    scaling `points` by the one global factor that makes it smallest.

    Both clouds must share their origin (the first camera) and orientation, as a fused cloud and the
    one fused from the ground truth do. The scale is searched (bounded Brent, on its logarithm)
    within `SCALE_SEARCH_FACTOR` of the ratio of the clouds' median distances to the origin. The
    result is in the reference's units.
    """
    points = np.asarray(points, dtype=np.float64)
    reference_points = np.asarray(reference_points, dtype=np.float64)
    for name, cloud in (("points", points), ("reference_points", reference_points)):
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
            raise ValueError(f"{name} must have shape (N, 3) with N >= 1, got {cloud.shape}")
    norm, reference_norm = (float(np.median(np.linalg.norm(cloud, axis=1))) for cloud in (points, reference_points))
    if not (norm > 0 and reference_norm > 0):
        raise ValueError("points or reference_points are all at the origin: no scale can be fitted")
    tree = cKDTree(reference_points)

    def median_distance(log_scale: float) -> float:
        return float(np.median(tree.query(np.exp(log_scale) * points)[0]))

    guess = np.log(reference_norm / norm)
    bound = np.log(SCALE_SEARCH_FACTOR)
    search = minimize_scalar(median_distance, bounds=(guess - bound, guess + bound), method="bounded")
    return min(median_distance(guess), float(search.fun))
