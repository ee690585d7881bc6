"""Test-time calibration of a camera's mount: the direction of travel off the optical axis that
explains one whole video best, through the networks' own depth and motions.

A camera on a car travels along a fixed direction in its own frame, off its optical axis by how
it is mounted (pitched down a few degrees, turned a little). An ego-motion network trained on
other cameras travels along their mean direction, and the error of that one direction dominates
its ATE (docs/findings.md, "Ego-motion on other cameras": one degree costs a 3-frame snippet at
0.8 m a frame an ATE of 0.010, a whole constant-motion baseline). The frames themselves fix it:
a translation off the axis moves near pixels more than far ones, which no rotation mimics.

`calibrate_mount` finds the one rotation `R_mount` (a yaw, then a pitch) of every predicted
translation, and one scale of them all, that minimises the mean L1 photometric error of warping
each neighbour pair both ways through the depth network's depth, inside the principled mask.
The rotations of the motions are kept. The search is a grid, coarse to fine over pooled frames:
on the eval family the cost was smooth and close to a bowl in the pitch, and a grid stays inside
its reach, where a Gauss-Newton step through a poor depth map need not. It reads only frames, no
ground truth. Measured: docs/findings.md, "Reading the mount from the test drive".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation

from vid2depth.eval.infer import DEFAULT_BATCH_SIZE, checked_images, predict_depth, resize_frames
from vid2depth.eval.pose import invert_rigid
from vid2depth.geometry.camera import scale_intrinsics
from vid2depth.geometry.shapes import check_shape
from vid2depth.geometry.warp import inverse_warp

MAX_ANGLE_DEG = 10.0
"""The coarse grid's reach in yaw and pitch, degrees either way: past the eval family's 2°
sideways and 5.5° vertical, and a KITTI camera's ~1°."""
LEVELS: tuple[tuple[int, float, float], ...] = ((4, MAX_ANGLE_DEG, 1.0), (2, 1.5, 0.5), (1, 0.5, 0.25))
"""`(pool, reach, step)` per level, coarse to fine: frames averaged over `pool x pool` pixels, a
grid of `±reach` degrees in both angles at `step` around the previous level's best."""
SCALES = tuple(float(s) for s in np.exp(np.linspace(np.log(0.25), np.log(4.0), 17)))
"""Factors of the translations tried at the coarse level, before the angles and again after them: a
network's depth and its motion agree in scale on its own cameras, not necessarily on another (on
the eval family's unseen cameras the best factor reached 3.4)."""
CHUNK = 64
"""Pairs warped at once by `photometric_cost` (memory, not the result)."""
MOUNT_AXES = ("vertical", "both")
"""What `calibrate_mount` may turn: the pitch alone, or the yaw too. The yaw is the weaker: a
sideways translation moves the image much as a turn does, which the motions' rotations already
hold, and through a poor depth map the fit trades one for the other (on the eval family's world
10, whose depth was hardly learned, it ran to -12° against a true +0.7°)."""
MAX_PAIRS = 256
"""Neighbour pairs a calibration reads at most, evenly spread over the video (both directions of
each are warped): enough for two angles, and a long KITTI sequence costs no more."""


@dataclass(frozen=True)
class MountCalibration:
    """What `calibrate_mount` found: the mount's yaw (positive: travel to the right, +x) and pitch
    (positive: travel upwards, -y) in degrees, the translations' scale, and the mean photometric
    error before (no rotation, scale 1) and after."""

    yaw_deg: float
    pitch_deg: float
    scale: float
    cost_before: float
    cost_after: float

    def rotation(self) -> np.ndarray:
        """`(3, 3)` `R_mount`: the rotation that `apply_mount` gives every translation."""
        return mount_rotation(self.yaw_deg, self.pitch_deg)


def mount_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """`(3, 3)` the rotation that turns the optical axis `(0, 0, 1)` to travel `yaw_deg` to the
    right (+x) and `pitch_deg` upwards (-y): a yaw about the camera's y axis, then a pitch about
    its x axis (a positive angle about x lifts +z towards -y)."""
    return Rotation.from_euler("yx", [yaw_deg, pitch_deg], degrees=True).as_matrix()


def apply_mount(motions: np.ndarray, rotation: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """`motions` `(..., 4, 4)` (`T_k_{k+1}`) with every translation turned by `rotation` `(3, 3)` and
    multiplied by `scale`; the rotations unchanged."""
    out = np.array(motions, dtype=np.float64, copy=True)
    out[..., :3, 3] = scale * out[..., :3, 3] @ np.asarray(rotation, dtype=np.float64).T
    return out


def snippet_pairs(motions: np.ndarray, starts: list[int] | range) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour pairs of snippet motions `(S, L - 1, 4, 4)` starting at frames `starts`:
    `(P,)` index of each pair's earlier frame `k` and `(P, 4, 4)` its `T_k_{k+1}`. A pair that
    several snippets hold is taken from the first."""
    motions = np.asarray(motions, dtype=np.float64)
    if motions.ndim != 4 or motions.shape[2:] != (4, 4) or len(motions) != len(starts):
        raise ValueError(f"motions must be (S, L - 1, 4, 4) with S = {len(starts)} starts, got {motions.shape}")
    seen: dict[int, np.ndarray] = {}
    for snippet, start in zip(motions, starts):
        for k, T in enumerate(snippet):
            seen.setdefault(int(start) + k, T)
    earlier = np.array(sorted(seen), dtype=np.int64)
    return earlier, np.stack([seen[k] for k in earlier])


def _pool(x: torch.Tensor, pool: int) -> torch.Tensor:
    return F.avg_pool2d(x, pool) if pool > 1 else x


@torch.no_grad()
def photometric_cost(
    images: torch.Tensor, depths: torch.Tensor, earlier: np.ndarray, motions: np.ndarray, K: torch.Tensor,
    pool: int = 1,
) -> float:
    """Mean L1 error (per channel, inside the principled mask) of rebuilding frame `k + 1` from
    frame `k` with `T_k_{k+1}` and frame `k` from `k + 1` with its inverse, over the pairs.

    Args:
        images: `(N, 3, H, W)` in [0, 1]; depths: `(N, 1, H, W)` z-depth; K: `(3, 3)` at `H x W`.
        earlier: `(P,)` frame `k` of each pair; motions: `(P, 4, 4)` its `T_k_{k+1}`.
        pool: average the frames and depths over `pool x pool` pixels first (the intrinsics are
            scaled by `1 / pool`; a remainder of rows or columns is dropped at the bottom and right,
            which leaves the pixel centres where the scaling puts them).
    """
    later = earlier + 1
    forward = torch.as_tensor(motions, dtype=images.dtype, device=images.device)
    backward = torch.as_tensor(invert_rigid(motions), dtype=images.dtype, device=images.device)
    K_level = scale_intrinsics(K, 1.0 / pool, 1.0 / pool)
    error = count = 0.0
    for start in range(0, len(earlier), CHUNK):
        part = slice(start, start + CHUNK)
        a, b = earlier[part], later[part]
        source = _pool(torch.cat([images[a], images[b]]), pool)
        target = _pool(torch.cat([images[b], images[a]]), pool)
        depth = _pool(torch.cat([depths[b], depths[a]]), pool)
        warped, mask = inverse_warp(source, depth, torch.cat([forward[part], backward[part]]),
                                    K_level.expand(len(source), 3, 3))
        error += float(((warped - target).abs() * mask).sum())
        count += float(mask.sum()) * images.shape[1]
    return error / max(count, 1.0)


def calibrate_mount(
    images: torch.Tensor, depths: torch.Tensor, earlier: np.ndarray, motions: np.ndarray, K: torch.Tensor,
    axes: str = "vertical",
    max_pairs: int = MAX_PAIRS,
) -> MountCalibration:
    """The mount rotation and translation scale that minimise `photometric_cost` over a video.

    Args:
        images: `(N, 3, H, W)` the video's frames in [0, 1].
        depths: `(N, 1, H, W)` the depth network's depth of each frame.
        earlier, motions: the neighbour pairs `(P,)` and their `T_k_{k+1}` `(P, 4, 4)`
            (`snippet_pairs`), as the ego-motion network predicted them.
        K: `(3, 3)` intrinsics at `H x W`.
        axes: "vertical", the pitch alone (the yaw held at 0), or "both" (`MOUNT_AXES`).
        max_pairs: read at most this many pairs, evenly spread (`MAX_PAIRS`).
    Returns:
        the `MountCalibration`; `apply_mount(motions, result.rotation())` corrects the motions (the
        scale, a nuisance of the fit, is not needed for a scale-aligned trajectory).
    """
    dims = check_shape(images, ("N", 3, "H", "W"), "images")
    check_shape(depths, ("N", 1, "H", "W"), "depths", dims)
    check_shape(K, (3, 3), "K")
    earlier = np.asarray(earlier, dtype=np.int64)
    motions = np.asarray(motions, dtype=np.float64)
    if earlier.ndim != 1 or motions.shape != (len(earlier), 4, 4):
        raise ValueError(f"earlier must be (P,) and motions (P, 4, 4), got {earlier.shape} and {motions.shape}")
    if len(earlier) == 0:
        raise ValueError("calibrating a mount needs at least one pair of neighbouring frames")
    if earlier.min() < 0 or earlier.max() + 1 >= dims["N"]:
        raise ValueError(f"pairs name frames {earlier.min()}..{earlier.max() + 1}, but there are {dims['N']} frames")
    if not np.all(np.isfinite(motions)):
        raise ValueError("the motions to calibrate a mount from contain non-finite values")
    if axes not in MOUNT_AXES:
        raise ValueError(f"axes must be one of {MOUNT_AXES}, got {axes!r}")
    if len(earlier) > max_pairs:
        keep = np.unique(np.linspace(0, len(earlier) - 1, max_pairs).round().astype(np.int64))
        earlier, motions = earlier[keep], motions[keep]

    def cost(yaw: float, pitch: float, scale: float, pool: int) -> float:
        return photometric_cost(images, depths, earlier, apply_mount(motions, mount_rotation(yaw, pitch), scale), K, pool)

    def best_angles(yaw: float, pitch: float, scale: float, pool: int, reach: float, step: float) -> tuple[float, float]:
        offsets = np.arange(-reach, reach + step / 2, step)
        grid = [(yaw + dy, pitch + dp) for dy in (offsets if axes == "both" else (0.0,)) for dp in offsets]
        return min(grid, key=lambda angles: cost(*angles, scale, pool))

    def best_scale(yaw: float, pitch: float, scales, pool: int) -> float:
        return min(scales, key=lambda s: cost(yaw, pitch, s, pool))

    # The coarse level alternates: the scale at the axis, the angles, the scale again (a depth
    # map's scale on an unseen camera can be off by 2x or more), the angles again.
    (pool, reach, step), *finer = LEVELS
    scale = best_scale(0.0, 0.0, SCALES, pool)
    yaw, pitch = best_angles(0.0, 0.0, scale, pool, reach, step)
    scale = best_scale(yaw, pitch, SCALES, pool)
    yaw, pitch = best_angles(0.0, 0.0, scale, pool, reach, step)
    scale = best_scale(yaw, pitch, [scale * f for f in np.exp(np.linspace(-0.2, 0.2, 9))], pool)
    for pool, reach, step in finer:
        yaw, pitch = best_angles(yaw, pitch, scale, pool, reach, step)
    return MountCalibration(float(yaw), float(pitch), float(scale),
                            cost_before=cost(0.0, 0.0, 1.0, 1), cost_after=cost(yaw, pitch, scale, 1))


def calibrated_snippet_motions(
    depth_net: torch.nn.Module,
    frames: np.ndarray,
    motions: np.ndarray,
    starts: list[int] | range,
    K: np.ndarray,
    height: int,
    width: int,
    axes: str = "vertical",
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> tuple[np.ndarray, MountCalibration]:
    """Snippet motions `(S, L - 1, 4, 4)` of a video with its mount calibrated (`calibrate_mount`),
    and the calibration.

    The frames `(N, H, W, 3)` (RGB uint8, `K` `(3, 3)` their intrinsics) are squashed to the
    networks' `height x width`, as the ego-motion network saw them (`predict_snippet_motions`'
    "squash"), and the depth network's depth of each is read there.
    """
    frames = checked_images(frames)
    in_height, in_width = frames[0].shape[:2]
    if any(frame.shape[:2] != (in_height, in_width) for frame in frames):
        raise ValueError("calibrating a mount takes the frames of one video, all of one size")
    resized = resize_frames(frames, height, width)  # (N, height, width, 3)
    depth = predict_depth(depth_net, resized, height, width, device, batch_size, progress, shape="squash")
    images = torch.from_numpy(np.ascontiguousarray(resized)).permute(0, 3, 1, 2).float() / 255
    K_net = scale_intrinsics(torch.as_tensor(np.asarray(K, dtype=np.float32)), width / in_width, height / in_height)
    earlier, pairs = snippet_pairs(motions, starts)
    calibration = calibrate_mount(images, torch.from_numpy(depth)[:, None], earlier, pairs, K_net, axes)
    return apply_mount(motions, calibration.rotation()), calibration
