"""A tiny rendered world for training tests: a textured corridor seen by a moving camera.

The corridor is rendered analytically (ray-plane intersections), so every example is
geometrically exact and its ground-truth depth is known: floor 1 m below the camera, ceiling
1.5 m above, walls 2 m left and 2.5 m right, an end wall far ahead. Textures are sums of
sinusoids in the plane's own coordinates, supersampled 2x2 against aliasing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vid2depth.config import Config, load_config
from vid2depth.data.format import ExampleRef, write_example, write_split

HEIGHT, WIDTH, FRAMES = 32, 96, 3
TEXTURE_FREQUENCY = 6.0
FLOOR_Y, CEILING_Y, LEFT_X, RIGHT_X, END_Z = 1.0, -1.5, -2.0, 2.5, 60.0


def corridor_intrinsics(height: int, width: int) -> np.ndarray:
    f = width / 2.0  # 90 degree horizontal field of view
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _texture(a: np.ndarray, b: np.ndarray, plane: int) -> np.ndarray:
    """RGB in [0.1, 0.9] from the plane's coordinates `(a, b)`; a fixed pattern per plane."""
    rng = np.random.default_rng(100 + plane)
    out = np.full(a.shape + (3,), 0.5)
    for _ in range(6):
        fa, fb = rng.uniform(-TEXTURE_FREQUENCY, TEXTURE_FREQUENCY, size=2)
        phase = rng.uniform(0, 2 * np.pi)
        weights = rng.uniform(-0.1, 0.1, size=3)
        out += np.sin(fa * a + fb * b + phase)[..., None] * weights
    return np.clip(out, 0.1, 0.9)


def render(camera: np.ndarray, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Image `(H, W, 3)` float in [0, 1] and depth `(H, W)` from a camera at `camera` looking along +z."""
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    dx = (u - K[0, 2]) / K[0, 0]
    dy = (v - K[1, 2]) / K[1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        candidates = np.stack(
            [
                np.where(dy > 0, (FLOOR_Y - camera[1]) / dy, np.inf),
                np.where(dy < 0, (CEILING_Y - camera[1]) / dy, np.inf),
                np.where(dx < 0, (LEFT_X - camera[0]) / dx, np.inf),
                np.where(dx > 0, (RIGHT_X - camera[0]) / dx, np.inf),
                np.full_like(dx, END_Z - camera[2]),
            ]
        )
    plane = candidates.argmin(axis=0)
    depth = candidates.min(axis=0)  # the ray's z component is 1, so its parameter is the depth
    x, y, z = camera[0] + depth * dx, camera[1] + depth * dy, camera[2] + depth
    coords = [(x, z), (x, z), (y, z), (y, z), (x, y)]
    image = np.zeros((height, width, 3))
    for index, (a, b) in enumerate(coords):
        hit = plane == index
        image[hit] = _texture(a[hit], b[hit], index)
    return image, depth


def render_frame(camera: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """uint8 image (supersampled 2x2) and float32 depth at `height x width`."""
    K2 = corridor_intrinsics(2 * height, 2 * width)
    fine, _ = render(camera, K2, 2 * height, 2 * width)
    image = fine.reshape(height, 2, width, 2, 3).mean(axis=(1, 3))
    _, depth = render(camera, corridor_intrinsics(height, width), height, width)
    return (image * 255 + 0.5).astype(np.uint8), depth.astype(np.float32)


def write_corridor_dataset(
    root: Path, num_train: int, num_val: int, height: int = HEIGHT, width: int = WIDTH, seed: int = 0
) -> Path:
    """Examples of FRAMES frames from random positions, the camera moving 0.1-0.3 m per frame
    forward and as much sideways (lateral motion gives parallax everywhere in the image, forward
    motion none near the centre)."""
    rng = np.random.default_rng(seed)
    K = corridor_intrinsics(height, width)
    refs = []
    for i in range(num_train + num_val):
        start = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2), rng.uniform(0.0, 30.0)])
        step = np.array([rng.uniform(-0.3, 0.3), 0.0, rng.uniform(0.1, 0.3)])
        frames, depths = zip(*(render_frame(start + k * step, height, width) for k in range(FRAMES)))
        ref = ExampleRef("corridor", f"{i:06d}")
        write_example(root, ref, list(frames), K, depths=list(depths))
        refs.append(ref)
    write_split(root, "train", refs[:num_train])
    write_split(root, "val", refs[num_train:])
    return root


def tiny_config(root: Path, *overrides: str) -> Config:
    """A config small enough to train a few steps in a second or two on a CPU."""
    return load_config(
        None,
        [
            f"data.root={root}",
            f"data.height={HEIGHT}",
            f"data.width={WIDTH}",
            "data.num_workers=0",
            "model.width=0.125",
            "model.pose_width=0.125",
            "loss.icp_weight=0",
            "train.batch_size=2",
            "train.epochs=1",
            "train.log_every=1",
            "train.image_log_every=2",
            "train.device=cpu",
            *overrides,
        ],
    )
