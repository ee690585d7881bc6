"""Camera motion along a scene's route: "drive" (a car), "handheld" (a phone on a bike, sampled
every 6th frame) and "bike" (the same at the full 30 fps, with the shake of a real hand-held ride).

Poses are camera-to-world `T_world_cam` in the scene's world frame (x right, y down, z forward;
see `scene.py`), with the camera axes of docs/conventions.md. The camera rotation is
R = Ry(yaw) @ Rx(pitch) @ Rz(roll): yaw follows the route's heading plus shake, a positive pitch
looks up, and roll turns the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from vid2depth.choices import MOTION_KINDS
from vid2depth.data.synthetic.scene import Route



@dataclass(frozen=True)
class MotionProfile:
    step: float
    """Mean distance travelled between frames, metres."""
    step_variation: float
    """Relative standard deviation of the (smoothly varying) speed."""
    fps: float
    """Frame rate the motion is sampled at (used for videos)."""
    height: float
    """Mean camera height above the ground, metres."""
    hfov_deg: float
    """Default horizontal field of view, degrees."""
    pitch_deg: float
    """Mean pitch, degrees (negative looks down)."""
    shake_deg: tuple[float, float, float]
    """Standard deviations of the slow (correlated) yaw, pitch and roll shake, degrees."""
    jitter_deg: float
    """Standard deviation of independent per-frame rotation jitter on each axis, degrees."""
    sway: tuple[float, float]
    """Standard deviations of the slow lateral and vertical translation shake, metres."""
    shake_frames: float
    """Correlation length of the slow shake, frames."""


MOTIONS: dict[str, MotionProfile] = {
    # KITTI: ~10 m/s at 10 Hz, camera 1.65 m above the road, ~81 degree horizontal field of view.
    "drive": MotionProfile(step=1.0, step_variation=0.15, fps=10.0, height=1.65, hfov_deg=81.0, pitch_deg=0.0,
                           shake_deg=(0.3, 0.2, 0.15), jitter_deg=0.03, sway=(0.05, 0.01), shake_frames=15.0),
    # The paper's bike videos: a hand-held phone, 50.9 degree field of view, 30 fps sampled every
    # 6th frame; slower than a car and unstabilised.
    "handheld": MotionProfile(step=0.7, step_variation=0.25, fps=5.0, height=1.4, hfov_deg=50.9, pitch_deg=-3.0,
                              shake_deg=(2.0, 1.5, 2.5), jitter_deg=0.5, sway=(0.15, 0.04), shake_frames=4.0),
    # A hand-held phone video of a bicycle ride at its full 30 fps (docs/findings.md): about 0.3 m
    # and 0.9 degrees of rotation per frame, 2.3 degrees over three frames (a shake correlated over
    # a few frames), 50.9 degree field of view. Rotation then moves the image about twice as far
    # as the forward motion's parallax does.
    "bike": MotionProfile(step=0.3, step_variation=0.1, fps=30.0, height=1.3, hfov_deg=50.9, pitch_deg=-3.0,
                          shake_deg=(2.2, 1.8, 2.2), jitter_deg=0.15, sway=(0.05, 0.02), shake_frames=3.0),
}


def motion_profile(name: str) -> MotionProfile:
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; expected one of {MOTION_KINDS}")
    return MOTIONS[name]


def smooth_noise(rng: np.random.Generator, length: int, correlation: float) -> np.ndarray:
    """Gaussian-filtered white noise of unit standard deviation, (length,)."""
    pad = int(np.ceil(4 * correlation)) + 1
    white = rng.standard_normal(length + 2 * pad)
    if correlation <= 0:
        return white[pad:pad + length]
    delta = np.zeros(2 * pad + 1)
    delta[pad] = 1.0
    gain = np.sqrt(np.sum(gaussian_filter1d(delta, correlation, mode="constant") ** 2))
    return gaussian_filter1d(white, correlation, mode="constant")[pad:pad + length] / gain


def travel_distances(motion: MotionProfile, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Arclength along the route of every frame, starting at 0, (num_frames,)."""
    speed = 1.0 + motion.step_variation * smooth_noise(rng, max(num_frames - 1, 1), 20.0)
    steps = motion.step * np.clip(speed, 0.3, None)[: num_frames - 1]
    return np.concatenate([[0.0], np.cumsum(steps)])


def rotation_ry_rx_rz(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Ry(yaw) @ Rx(pitch) @ Rz(roll), (N, 3, 3)."""
    n = len(yaw)
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    zeros, ones = np.zeros(n), np.ones(n)
    Ry = np.stack([cy, zeros, sy, zeros, ones, zeros, -sy, zeros, cy], axis=1).reshape(n, 3, 3)
    Rx = np.stack([ones, zeros, zeros, zeros, cp, -sp, zeros, sp, cp], axis=1).reshape(n, 3, 3)
    Rz = np.stack([cr, -sr, zeros, sr, cr, zeros, zeros, zeros, ones], axis=1).reshape(n, 3, 3)
    return Ry @ Rx @ Rz


def camera_poses(
    route: Route, motion: MotionProfile, distances: np.ndarray, lateral: float, rng: np.random.Generator
) -> np.ndarray:
    """Camera-to-world poses `T_world_cam` (N, 4, 4) at arclengths `distances` along `route`.

    Args:
        route: the scene's route.
        motion: speed, height and shake.
        distances: (N,) arclength of every frame.
        lateral: mean lateral offset from the route's centre line (positive right).
        rng: source of the shake.
    """
    n = len(distances)
    shake = [np.deg2rad(s) * smooth_noise(rng, n, motion.shake_frames) for s in motion.shake_deg]
    jitter = [np.deg2rad(motion.jitter_deg) * rng.standard_normal(n) for _ in range(3)]
    sway = motion.sway[0] * smooth_noise(rng, n, motion.shake_frames)
    bob = motion.sway[1] * smooth_noise(rng, n, motion.shake_frames)
    x, z, heading = route.frame_at(distances, lateral + sway)
    yaw = heading + shake[0] + jitter[0]
    pitch = np.deg2rad(motion.pitch_deg) + shake[1] + jitter[1]
    roll = shake[2] + jitter[2]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rotation_ry_rx_rz(yaw, pitch, roll)
    T[:, 0, 3] = x
    T[:, 1, 3] = -(motion.height + bob)
    T[:, 2, 3] = z
    return T
