"""The release's training augmentations, as pure functions over one example.

One example is `N` frames of the same clip; every transform is applied identically to all its
frames (a different colour or crop per frame would break photometric consistency). Order, as
in the release: gamma, brightness, per-channel colour, clip to [0, 1]; then a random zoom of
each axis by a factor in [1, 1.15] followed by a random crop back to the original size, with
the intrinsics scaled and shifted to match. `rotate_cameras`, the frames as seen by turned
cameras, serves the rotation-consistency loss (`vid2depth.losses.rotation`).

Randomness comes from an explicit `numpy.random.Generator` seeded by (seed, epoch, index)
(`example_rng`), so an example's augmentation does not depend on worker processes, on the
order in which examples are read, or on whether the run was resumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from vid2depth.config import DataConfig
from vid2depth.geometry.camera import crop_intrinsics, invert_intrinsics, pixel_grid, scale_intrinsics
from vid2depth.geometry.pose import euler_to_rotation
from vid2depth.geometry.shapes import check_shape


@dataclass(frozen=True)
class AugmentParams:
    """One draw of the augmentations for one example."""

    gamma: float
    """Exponent applied to the [0, 1] intensities."""
    brightness: float
    """Factor on all channels."""
    color: tuple[float, float, float]
    """Factors on R, G, B."""
    zoom_height: int
    """Height of the zoomed image, >= the frame height."""
    zoom_width: int
    """Width of the zoomed image, >= the frame width."""
    top: int
    """First row of the crop in the zoomed image."""
    left: int
    """First column of the crop in the zoomed image."""


def example_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of example `index` in `epoch`: a pure function of the three numbers."""
    return np.random.default_rng([seed, epoch, index])


def sample_augment_params(rng: np.random.Generator, config: DataConfig, height: int, width: int) -> AugmentParams:
    """Draw the augmentation of one `height x width` example from the ranges in `config`."""
    gamma = float(rng.uniform(*config.gamma_range))
    brightness = float(rng.uniform(*config.brightness_range))
    color = tuple(float(c) for c in rng.uniform(*config.color_range, size=3))
    scale_x, scale_y = (float(s) for s in rng.uniform(*config.scale_range, size=2))
    # Truncation, as the release sized its zoomed image; the exact factor used for the
    # intrinsics is then zoomed size / original size.
    zoom_height = max(height, math.floor(height * scale_y))
    zoom_width = max(width, math.floor(width * scale_x))
    top = int(rng.integers(0, zoom_height - height + 1))
    left = int(rng.integers(0, zoom_width - width + 1))
    return AugmentParams(gamma, brightness, color, zoom_height, zoom_width, top, left)  # type: ignore[arg-type]


def photometric_augment(
    images: torch.Tensor, gamma: float, brightness: float, color: tuple[float, float, float]
) -> torch.Tensor:
    """`clip(images ** gamma * brightness * color[c], 0, 1)`, the same for every frame.

    Args:
        images: `(N, 3, H, W)` in [0, 1].
    Returns:
        `(N, 3, H, W)` in [0, 1].
    """
    check_shape(images, ("N", 3, "H", "W"), "images")
    factors = torch.tensor(color, dtype=images.dtype, device=images.device).view(1, 3, 1, 1) * brightness
    return (images.clamp(min=0.0) ** gamma * factors).clamp(0.0, 1.0)


def zoom_and_crop(
    images: torch.Tensor,
    K: torch.Tensor,
    zoom_height: int,
    zoom_width: int,
    top: int,
    left: int,
    depth: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Resize to `zoom_height x zoom_width`, then crop back to the input size at `(top, left)`.

    Images are resized bilinearly with `align_corners=False`, which maps pixel centres by
    `(u + 0.5) s - 0.5`, the rule `scale_intrinsics` applies to the intrinsics. Depth is resized
    with `nearest-exact` (the same centre rule) so that invalid zeros are never blended into
    valid depths.

    Args:
        images: `(N, C, H, W)`.
        K: `(3, 3)` intrinsics of one frame.
        depth: optional `(N, 1, H, W)`.
    Returns:
        images `(N, C, H, W)`, intrinsics `(3, 3)`, depth `(N, 1, H, W)` or None.
    """
    dims = check_shape(images, ("N", "C", "H", "W"), "images")
    check_shape(K, (3, 3), "K")
    height, width = dims["H"], dims["W"]
    if depth is not None:
        check_shape(depth, (dims["N"], 1, height, width), "depth")
    if zoom_height < height or zoom_width < width:
        raise ValueError(f"zoomed size {zoom_height}x{zoom_width} is smaller than the crop {height}x{width}")
    if not (0 <= top <= zoom_height - height and 0 <= left <= zoom_width - width):
        raise ValueError(f"crop at top={top}, left={left} does not fit in {zoom_height}x{zoom_width}")
    size = (zoom_height, zoom_width)
    rows, cols = slice(top, top + height), slice(left, left + width)
    zoomed = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
    out_images = zoomed[..., rows, cols]
    out_K = crop_intrinsics(scale_intrinsics(K, zoom_width / width, zoom_height / height), left, top)
    out_depth = None
    if depth is not None:
        out_depth = F.interpolate(depth, size=size, mode="nearest-exact")[..., rows, cols]
    return out_images.contiguous(), out_K, None if out_depth is None else out_depth.contiguous()


def rotate_cameras(images: torch.Tensor, K: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Each frame as its camera would have seen it turned about its centre by a rotation of its own.

    A rotation about the centre of projection moves every pixel by the homography `K R K^-1`,
    whatever the depth of the scene, so the new frames are exact images of the same rigid scene
    from cameras `C_k R_k` (up to the resampling and the few border pixels the turned view
    newly sees, which repeat the edge). The motion between neighbours becomes
    `R_k^-1 T_k_{k+1} R_{k+1}`, still rigid: the photometric and 3D losses hold unchanged, and
    the ego-motion network sees rotations it would otherwise rarely see.

    Args:
        images: `(N, C, H, W)`; K: `(3, 3)`; angles: `(N, 3)` per frame `(rx, ry, rz)` radians,
            `R_k = Rx Ry Rz` (the pose vectors' convention), mapping the turned camera's
            coordinates to the original camera's.
    Returns:
        `(N, C, H, W)`.
    """
    dims = check_shape(images, ("N", "C", "H", "W"), "images")
    check_shape(K, (3, 3), "K")
    check_shape(angles, (dims["N"], 3), "rotation angles")
    height, width = dims["H"], dims["W"]
    work = torch.float64
    K64 = K.to(work)
    homography = K64 @ euler_to_rotation(angles.to(work)) @ invert_intrinsics(K64[None])  # (N, 3, 3)
    grid = pixel_grid(height, width, images.device, work)
    rays = torch.cat([grid, torch.ones_like(grid[..., :1])], dim=-1).reshape(-1, 3)  # (H W, 3)
    source = torch.einsum("nij,pj->npi", homography, rays)
    pixels = source[..., :2] / source[..., 2:]  # (N, H W, 2), absolute, pixel centres at integers
    # grid_sample's align_corners=True puts -1 and +1 on the centres of the first and last pixels.
    scale = torch.tensor([2.0 / (width - 1), 2.0 / (height - 1)], dtype=work, device=images.device)
    normalized = (pixels * scale - 1.0).reshape(dims["N"], height, width, 2).to(images.dtype)
    return F.grid_sample(images, normalized, mode="bilinear", padding_mode="border", align_corners=True)


def augment_example(
    images: torch.Tensor, K: torch.Tensor, params: AugmentParams, depth: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Apply one draw of all augmentations to an example.

    Args:
        images: `(N, 3, H, W)` in [0, 1]; K: `(3, 3)`; depth: optional `(N, 1, H, W)`.
    Returns:
        images `(N, 3, H, W)` in [0, 1], intrinsics `(3, 3)`, depth `(N, 1, H, W)` or None.
    """
    images = photometric_augment(images, params.gamma, params.brightness, params.color)
    images, K, depth = zoom_and_crop(images, K, params.zoom_height, params.zoom_width, params.top, params.left, depth)
    return images, K, depth
