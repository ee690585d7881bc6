"""The imaging chain of the evaluation worlds: from a frame rendered `factor` times finer than the
output to the stored pixels.

In order: the renderer's exposure gain (`Renderer.render_with_labels(exposure=...)`), motion blur
along each pixel's image motion during the shutter time, vignetting, white balance and sensor
noise, 8-bit quantisation, the reduction to the output size with `prepare`'s own resize (PIL's
box reduction by the integer factor: an area average, as `vid2depth prepare` reduces a KITTI
frame), and a JPEG round trip at the world's quality. The output's intrinsics are the finer
render's reduced by the exact pixel-centre rule (`supersampled_intrinsics` inverts it).
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image
from scipy.ndimage import map_coordinates

from vid2depth.data.prepare import View, fit_frame, scale_intrinsics_np

SKY_DEPTH = 1e4
"""Depth (m) given to the sky when blurring: far enough that only the rotation moves it."""
MAX_BLUR_SAMPLES = 5
"""Most samples along a pixel's blur path: the reduction to the output size averages over the gaps."""


def supersampled_intrinsics(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics (3, 3) of an image `factor` times larger than the one of `K` (3, 3), such that
    reducing it by `factor` (`scale_intrinsics_np(., 1 / factor, 1 / factor)`) gives `K` back."""
    return scale_intrinsics_np(K, factor, factor)


def image_motion(depth: np.ndarray, K: np.ndarray, T_prev_cur: np.ndarray, T_next_cur: np.ndarray) -> np.ndarray:
    """Each pixel's image motion per frame (H, W, 2) as (du, dv): half the displacement between
    where its point (`depth` (H, W), 0 = sky) projects in the previous and in the next camera.

    `T_prev_cur`, `T_next_cur` (4, 4) map the current camera's points into those cameras. Where
    the point is behind either camera the motion is 0.
    """
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = np.where(depth > 0, depth, SKY_DEPTH).astype(np.float64)
    points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)  # (H, W, 3)
    projected, valid = [], np.ones((H, W), dtype=bool)
    for T in (T_prev_cur, T_next_cur):
        moved = points @ T[:3, :3].T + T[:3, 3]
        valid &= moved[..., 2] > 0.1
        zs = np.maximum(moved[..., 2], 0.1)
        projected.append(np.stack([K[0, 0] * moved[..., 0] / zs + K[0, 2], K[1, 1] * moved[..., 1] / zs + K[1, 2]],
                                  axis=-1))
    return np.where(valid[..., None], 0.5 * (projected[1] - projected[0]), 0.0)


def motion_blur(image: np.ndarray, motion: np.ndarray, fraction: float) -> np.ndarray:
    """`image` (H, W, 3) float averaged along `fraction` of each pixel's image motion (H, W, 2)
    per frame, centred on the pixel (the frame's instant is the middle of its exposure).

    The blur of a static scene up to occlusions: each pixel gathers the colours along its own
    motion, so a moving object (whose motion is not the camera's) is blurred as if it stood still.
    """
    blur = fraction * motion
    length = float(np.abs(blur).max(initial=0.0))
    samples = int(min(MAX_BLUR_SAMPLES, np.ceil(length) + 1))
    if length < 0.25 or samples < 2:
        return image
    H, W = image.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    out = np.zeros_like(image, dtype=np.float32)
    for tau in np.linspace(-0.5, 0.5, samples):
        coords = np.stack([v + tau * blur[..., 1], u + tau * blur[..., 0]])
        for c in range(image.shape[2]):
            out[..., c] += map_coordinates(image[..., c], coords, order=1, mode="nearest")
    return out / samples


def sensor(image: np.ndarray, vignetting: float, white_balance: tuple[float, float, float], noise_std: float,
           rng: np.random.Generator) -> np.ndarray:
    """`image` (H, W, 3) float in [0, 1] through the lens and the sensor: vignetting (gain
    1 - vignetting r^2, r = 1 at the corners), white balance gains, Gaussian noise of `noise_std`
    8-bit levels; returns (H, W, 3) uint8."""
    H, W = image.shape[:2]
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    r2 = ((u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    gain = (1.0 - vignetting * r2)[..., None] * np.asarray(white_balance, dtype=np.float32)
    levels = 255.0 * image * gain + noise_std * rng.standard_normal(image.shape).astype(np.float32)
    return np.clip(np.round(levels), 0, 255).astype(np.uint8)


def reduce(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """`image` (h, w, 3) uint8 resized to (height, width, 3) as `vid2depth prepare` resizes a frame."""
    return fit_frame(image, View("", 0, 0, image.shape[0], image.shape[1]), height, width)


def jpeg_round_trip(image: np.ndarray, quality: int) -> np.ndarray:
    """`image` (H, W, 3) uint8 encoded as a JPEG of `quality` (PIL's, 4:2:0) and decoded."""
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=int(quality))
    buffer.seek(0)
    with Image.open(buffer) as decoded:
        return np.asarray(decoded.convert("RGB"))
