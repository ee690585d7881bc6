"""Rotation consistency: a self-supervised signal that makes the ego-motion network measure rotation.

A camera turned about its centre of projection sees its image moved by the homography
`K R K^-1`, whatever the depth of the scene (`vid2depth.data.augment.rotate_cameras`). So from
a training snippet one can make a second snippet, each frame `k` turned by a random rotation
`R_k` of its own, whose motions between neighbours are known exactly from the first's:

    T'_k_{k+1} = R_k^-1 T_k_{k+1} R_{k+1}.

The loss asks the ego-motion network's prediction on the turned snippet to equal that of the
original snippet composed with the known rotations. It needs no ground truth: the rotations are
the loss's own. It teaches the network what the photometric loss teaches slowly (measured on the
demo's data: a network trained with the paper's losses did not change its predicted yaw at all
when the test frames were turned, docs/findings.md): that a rotation of the frames is a
rotation of the camera, however the scene looks.

Both snippets are cropped by the same margin, larger than any pixel's move under the drawn
rotations, so that neither shows the turned frames' edges (`rotate_cameras` repeats the edge
pixels where the turned view sees beyond the original): the network cannot tell the turned
snippet from the edges, only from the motion between its frames.

This is not in the paper; `loss.rotation_consistency_weight = 0` (the default) leaves it out.
"""

from __future__ import annotations

import math

import torch

from vid2depth.data.augment import rotate_cameras
from vid2depth.geometry.camera import invert_intrinsics
from vid2depth.geometry.pose import euler_to_rotation, mat_to_pose_vec, pose_vec_to_mat
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape

MIN_CROPPED_SIZE = 16
"""The crop must leave at least this many pixels on each axis (the ego-motion network's seven
stride-2 convolutions need some image to look at)."""


@float32_island
def turned_motion(motion: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """The motions between neighbours after each frame's camera is turned by its own rotation.

    Args:
        motion: `(B, N - 1, 6)` pose vectors of `T_k_{k+1}` (docs/conventions.md).
        angles: `(B, N, 3)` per frame `(rx, ry, rz)` radians, `R_k = Rx Ry Rz` mapping the turned
            camera's coordinates to the original camera's, as `rotate_cameras`.
    Returns:
        `(B, N - 1, 6)`: `R_k^-1 T_k_{k+1} R_{k+1}` as pose vectors.
    """
    dims = check_shape(motion, ("B", "P", 6), "motion")
    check_shape(angles, (dims["B"], dims["P"] + 1, 3), "rotation angles")
    batch, pairs = dims["B"], dims["P"]
    R = euler_to_rotation(angles.reshape(-1, 3).to(motion.dtype)).reshape(batch, pairs + 1, 3, 3)
    T = pose_vec_to_mat(motion.reshape(-1, 6)).reshape(batch, pairs, 4, 4)
    rotation = torch.zeros(batch, pairs + 1, 4, 4, dtype=motion.dtype, device=motion.device)
    rotation[..., :3, :3] = R
    rotation[..., 3, 3] = 1.0
    # R^-1 = R^T for a rotation; the 4x4 rotations have no translation.
    turned = rotation[:, :-1].transpose(-1, -2) @ T @ rotation[:, 1:]
    return mat_to_pose_vec(turned.reshape(-1, 4, 4)).reshape(batch, pairs, 6)


def turn_margin(K: torch.Tensor, angles: torch.Tensor, height: int, width: int) -> int:
    """Pixels to crop from every side so that no turned frame shows what its camera did not see.

    A pixel of the turned frame samples the original at `K R K^-1` of itself; the largest move
    over the image of such a map (a rotation by at most a few degrees) is at a corner. The margin
    is that move rounded up, plus one pixel for bilinear sampling.

    Args:
        K: `(B, 3, 3)`; angles: `(B, N, 3)` as `turned_motion`.
    """
    dims = check_shape(angles, ("B", "N", 3), "rotation angles")
    check_shape(K, (dims["B"], 3, 3), "K")
    K64 = K.to(torch.float64)
    R = euler_to_rotation(angles.reshape(-1, 3).to(torch.float64)).reshape(dims["B"], dims["N"], 3, 3)
    homography = K64[:, None] @ R @ invert_intrinsics(K64)[:, None]  # (B, N, 3, 3)
    corners = torch.tensor(
        [[0.0, 0.0, 1.0], [width - 1.0, 0.0, 1.0], [0.0, height - 1.0, 1.0], [width - 1.0, height - 1.0, 1.0]],
        dtype=torch.float64, device=K.device,
    )
    moved = torch.einsum("bnij,cj->bnci", homography, corners)
    moved = moved[..., :2] / moved[..., 2:]
    return int(math.ceil((moved - corners[:, :2]).abs().max().item())) + 1


def turned_snippets(
    images: torch.Tensor, K: torch.Tensor, max_angle: float, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A batch of snippets, the same snippets turned, both cropped alike, and the angles drawn.

    Args:
        images: `(B, N, 3, H, W)` in [0, 1]; K: `(B, 3, 3)` of those frames.
        max_angle: each frame's angle about each axis is uniform in `[-max_angle, max_angle]`
            radians.
        generator: random source of the angles (default: torch's global one).
    Returns:
        `(original, turned, angles)`: the two `(B, 3N, H - 2m, W - 2m)` stacks the ego-motion
        network takes, and the `(B, N, 3)` angles, as `turned_motion` takes them.
    Raises:
        ValueError: when the margin leaves less than `MIN_CROPPED_SIZE` pixels.
    """
    dims = check_shape(images, ("B", "N", 3, "H", "W"), "images")
    check_shape(K, (dims["B"], 3, 3), "K")
    batch, frames, height, width = dims["B"], dims["N"], dims["H"], dims["W"]
    angles = (torch.rand(batch, frames, 3, generator=generator, dtype=torch.float64) * 2 - 1) * max_angle
    angles = angles.to(images.device)
    turned = torch.stack([rotate_cameras(images[b], K[b], angles[b]) for b in range(batch)])
    m = turn_margin(K, angles, height, width)
    if min(height, width) - 2 * m < MIN_CROPPED_SIZE:
        raise ValueError(
            f"loss.rotation_consistency_angle={max_angle} turns {height}x{width} frames by up to {m - 1} pixels, "
            f"which leaves less than {MIN_CROPPED_SIZE} pixels after cropping them away; use a smaller angle"
        )

    def crop(x: torch.Tensor) -> torch.Tensor:
        return x[..., m:height - m, m:width - m].reshape(batch, frames * 3, height - 2 * m, width - 2 * m)

    return crop(images), crop(turned), angles


def rotation_consistency_loss(
    original_motion: torch.Tensor,
    turned_motion_predicted: torch.Tensor,
    angles: torch.Tensor,
    scale: float,
    rotation_only: bool = False,
) -> torch.Tensor:
    """Mean L1 distance between the prediction on the turned snippets and the original's
    prediction turned, per pose-vector component, in units of `scale` (the network's output
    scale, so that the loss weighs a component by how far the network's raw output must move).

    Args:
        original_motion, turned_motion_predicted: `(B, N - 1, 6)` in float32 or float64 (not
            bfloat16: the target is a product of rotations); angles: `(B, N, 3)`.
        rotation_only: compare the three rotation components only (`model.motion_model=vehicle`,
            whose translation follows from the rotation along the optical axis, which the turned
            camera does not share: the turned snippet's exact translation is not one it can predict).
    """
    target = turned_motion(original_motion, angles)
    error = turned_motion_predicted - target
    return (error[..., 3:] if rotation_only else error).abs().mean() / scale
