"""Parallax between video frames, and the frame stride that gives enough of it (`--every auto`).

Depth is learned from parallax: the part of the image motion that the camera's translation
causes, which differs with depth. Rotation moves the image too, but the same way at every depth,
so it teaches depth nothing; on a hand-held video it can move the image more than the forward
motion does, and a depth network trained on its consecutive frames collapses to a constant
(docs/findings.md). So the parallax of a pair of frames is measured as what is left of the image
motion once the best pure rotation is taken out:

1. ORB features (scikit-image) of both frames, matched with a cross-check and a ratio test;
2. the rotation R that best maps the bearing rays `K^-1 x` of frame a to those of frame b (a
   least-squares fit, scipy's `Rotation.align_vectors`), fitted again twice on the matches within
   three times the median residual, so that a few false matches do not bend it;
3. the residual of a match is the distance, in pixels, between its point in frame b and its point
   in frame a moved by R (`K R K^-1 x`); the parallax of the pair is the 90th percentile of the
   residuals, the parallax of the nearer points, which carry the depth signal (far points move
   by less than the features' own localisation noise, about a pixel at 416 pixels across, so a
   median is mostly noise). The parallax of a stride is the median over a few pairs.

Frames are measured at most `ANALYSIS_WIDTH` pixels wide. `choose_every` takes the smallest
stride whose parallax reaches `TARGET_PARALLAX` of the width: on the synthetic street that is 1
for the car (81 degrees, 1 m a frame), 2 for the 5-fps hand-held ride and 3 for the bike ride at
30 fps (0.3 m and 0.9 degrees a frame; `python scripts/handheld.py --parallax`). A stride gives
depth its parallax; it does not make the pose network learn the rotation (docs/findings.md).
The same fit also gives the turn, how far the rotation alone moves the matched points (their
median); where it is at least half the parallax at the chosen stride (`looks_hand_held`), the
video is taken for hand-held and `prepare video` says to train it with `--hand-held`.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation
from skimage.feature import ORB, match_descriptors

from vid2depth.data.prepare import scale_intrinsics_np

ANALYSIS_WIDTH = 416
"""Frames wider than this are measured downscaled to it (the parallax in pixels is at this size)."""
TARGET_PARALLAX = 0.015
"""Parallax, as a fraction of the frame width, that `choose_every` asks of a stride: 6.2 pixels at
416 across, a little below the 7.7 of consecutive frames of the synthetic car (the demo's data,
which its recipe learns from)."""
MAX_EVERY = 10
"""The largest stride `--every auto` considers."""
ANALYSED_FRAMES = 100
"""Frames from the start of each stream that `--every auto` measures."""
PAIRS_PER_STRIDE = 8
"""Frame pairs measured for each stride, spread over the analysed frames; their median counts."""
HAND_HELD_TURN = 0.5
"""`looks_hand_held`: the turn's share of the parallax from which a video is taken for hand-held,
between the synthetic car's 0.12 and the hand-held rides' 1.04-1.5."""
MIN_MATCHES = 12
"""A pair with fewer matched features has no parallax measurement."""


@dataclass(frozen=True)
class Features:
    """ORB keypoints of one frame: `xy` (M, 2) pixel coordinates (x right, y down) and their descriptors."""

    xy: np.ndarray
    descriptors: np.ndarray


def analysis_frame(image: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grey frame `(h, w)` in [0, 1] at most `ANALYSIS_WIDTH` wide, and its intrinsics.

    Args:
        image: `(H, W, 3)` uint8 RGB; K: `(3, 3)` intrinsics of that frame.
    """
    height, width = image.shape[:2]
    grey = Image.fromarray(image).convert("L")
    if width > ANALYSIS_WIDTH:
        size = (ANALYSIS_WIDTH, max(1, round(height * ANALYSIS_WIDTH / width)))
        grey = grey.resize(size, Image.Resampling.BILINEAR)
        K = scale_intrinsics_np(K, size[0] / width, size[1] / height)
    return np.asarray(grey, dtype=np.float64) / 255.0, K


def features(grey: np.ndarray) -> Features | None:
    """ORB features of a grey frame, None where it has too little texture for any."""
    orb = ORB(n_keypoints=300, fast_threshold=0.05)
    try:
        orb.detect_and_extract(grey)
    except RuntimeError:  # scikit-image raises when it finds no keypoint at all
        return None
    if len(orb.keypoints) < MIN_MATCHES:
        return None
    return Features(orb.keypoints[:, ::-1].copy(), orb.descriptors)


def rotation_residuals(xy_a: np.ndarray, xy_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel distances `(M,)` between the points `xy_b` and `xy_a` moved by the best pure rotation.

    Args:
        xy_a, xy_b: `(M, 2)` matched pixel coordinates in frames a and b, M >= 2.
        K: `(3, 3)` intrinsics of both frames.
    """
    return rotation_fit(xy_a, xy_b, K)[0]


def rotation_fit(xy_a: np.ndarray, xy_b: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`rotation_residuals`, and how far the best pure rotation alone moves each point of frame a.

    Returns:
        `(residuals, turn)`, both `(M,)` pixels: the residuals of `rotation_residuals`, and the
        distance between each `xy_a` and its point moved by the rotation, `K R K^-1 x`.
    """
    K_inv = np.linalg.inv(K)

    def rays(xy: np.ndarray) -> np.ndarray:
        homogeneous = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ K_inv.T
        return homogeneous / np.linalg.norm(homogeneous, axis=1, keepdims=True)

    a, b = rays(xy_a), rays(xy_b)
    keep = np.ones(len(a), dtype=bool)
    for _ in range(3):
        rotation, _ = Rotation.align_vectors(b[keep], a[keep])
        moved = rotation.apply(a) @ K.T
        residuals = np.linalg.norm(moved[:, :2] / moved[:, 2:] - xy_b, axis=1)
        # Refit on the matches the rotation explains best (a pixel at least, so that an exact fit keeps all).
        keep = residuals <= max(3.0 * float(np.median(residuals)), 1.0)
    return residuals, np.linalg.norm(moved[:, :2] / moved[:, 2:] - xy_a, axis=1)


def pair_motion(a: Features, b: Features, K: np.ndarray) -> tuple[float, float] | None:
    """`(parallax, turn)` of two frames in pixels: the parallax (see the module doc), and the median
    distance the best pure rotation moves the matched points (the image motion of the camera's
    turn); None with too few matches."""
    matches = match_descriptors(a.descriptors, b.descriptors, cross_check=True, max_ratio=0.8)
    if len(matches) < MIN_MATCHES:
        return None
    residuals, turn = rotation_fit(a.xy[matches[:, 0]], b.xy[matches[:, 1]], K)
    return float(np.percentile(residuals, 90)), float(np.median(turn))


def measure_motion(images: Iterable[np.ndarray], K: np.ndarray, max_every: int = MAX_EVERY,
                   pairs: int = PAIRS_PER_STRIDE) -> tuple[dict[int, float], dict[int, float], int]:
    """Parallax and turn of each stride 1..max_every (`pair_motion`'s, each the median over `pairs`
    pairs) from the start of a stream.

    Args:
        images: `(H, W, 3)` uint8 RGB frames in order (the first `ANALYSED_FRAMES` are used).
        K: intrinsics of those frames.
    Returns:
        `(parallax, turn, analysis width)`: `{stride: pixels at the analysis width}` each, over
        the same strides; a stride none of whose pairs matched is left out.
    """
    greys = []
    for image in images:
        grey, K_analysis = analysis_frame(image, K)
        greys.append(grey)
        if len(greys) == ANALYSED_FRAMES:
            break
    found: dict[int, Features | None] = {}

    def at(index: int) -> Features | None:
        if index not in found:
            found[index] = features(greys[index])
        return found[index]

    parallax, turn = {}, {}
    for every in range(1, min(max_every, len(greys) - 1) + 1):
        starts = np.unique(np.linspace(0, len(greys) - 1 - every, pairs).round().astype(int))
        values = [pair_motion(at(s), at(s + every), K_analysis) for s in starts
                  if at(s) is not None and at(s + every) is not None]
        values = [v for v in values if v is not None]
        if values:
            parallax[every] = float(np.median([v[0] for v in values]))
            turn[every] = float(np.median([v[1] for v in values]))
    width = greys[0].shape[1] if greys else 0
    return parallax, turn, width


def looks_hand_held(parallax: dict[int, float], turn: dict[int, float], every: int) -> bool:
    """Whether the camera's turn moves the image by at least `HAND_HELD_TURN` of the parallax at
    stride `every`: a hand-held video, which `vid2depth train --hand-held` is for
    (docs/findings.md). On the synthetic street at the stride `--every auto` picks, the bike
    ride's turn is 1.5x its parallax (11.1 against 7.4 pixels at 416 across, stride 3), the 5-fps
    hand-held ride's 1.04x (stride 2), the car's 0.12x (stride 1; `python scripts/handheld.py
    --parallax`)."""
    return turn.get(every, 0.0) >= HAND_HELD_TURN * parallax.get(every, float("inf"))


def choose_every(parallax: dict[int, float], width: int, target: float = TARGET_PARALLAX) -> int:
    """The smallest stride whose parallax reaches `target * width` pixels; else the one with the most.

    Raises:
        ValueError: no stride was measured (too few frames, or no texture to match).
    """
    if not parallax:
        raise ValueError("no frame pair could be matched to measure parallax")
    enough = [every for every, value in sorted(parallax.items()) if value >= target * width]
    return enough[0] if enough else max(parallax, key=parallax.get)
