"""Camera motion: speed, height, rotation convention, shake, forward ego-motion."""

from __future__ import annotations

import numpy as np
import pytest

from vid2depth.data.synthetic.scene import Route
from vid2depth.data.synthetic.trajectory import (
    MOTIONS,
    camera_poses,
    motion_profile,
    rotation_ry_rx_rz,
    smooth_noise,
    travel_distances,
)


def _poses(motion: str, n: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    profile = MOTIONS[motion]
    distances = travel_distances(profile, n, rng)
    return camera_poses(Route.random(rng, float(distances[-1])), profile, distances, 1.0, rng)


def test_rotation_order_and_axes():
    yaw, pitch, roll = np.array([0.3]), np.array([-0.2]), np.array([0.1])

    def elementary(axis, a):
        c, s = np.cos(a), np.sin(a)
        return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
                "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
                "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis]

    expected = elementary("y", 0.3) @ elementary("x", -0.2) @ elementary("z", 0.1)
    np.testing.assert_allclose(rotation_ry_rx_rz(yaw, pitch, roll)[0], expected, atol=1e-12)
    # A yaw turns the optical axis (z) towards +x; a positive pitch looks up (-y, as y is down).
    np.testing.assert_allclose(rotation_ry_rx_rz(np.array([0.5]), np.zeros(1), np.zeros(1))[0][:, 2],
                               [np.sin(0.5), 0, np.cos(0.5)], atol=1e-12)
    assert rotation_ry_rx_rz(np.zeros(1), np.array([0.1]), np.zeros(1))[0][1, 2] < 0


def _rotation_deg(relative: np.ndarray) -> np.ndarray:
    """Rotation angle of each relative pose (..., 4, 4), degrees."""
    cos = (np.trace(relative[..., :3, :3], axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def _relative(poses: np.ndarray, frames: int = 1) -> np.ndarray:
    """T_k_{k+frames} of every k, (N - frames, 4, 4)."""
    return np.linalg.inv(poses[:-frames]) @ poses[frames:]


@pytest.mark.parametrize("motion,step,height", [("drive", 1.0, 1.65), ("handheld", 0.7, 1.4), ("bike", 0.3, 1.3)])
def test_speed_height_and_valid_rotations(motion, step, height):
    poses = _poses(motion)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.mean() == pytest.approx(step, rel=0.3)
    assert -poses[:, 1, 3].mean() == pytest.approx(height, abs=0.1)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@pytest.mark.parametrize("motion", ["drive", "handheld", "bike"])
def test_ego_motion_points_forward(motion):
    # docs/conventions.md: T_k_{k+1} = inverse(P_k) @ P_{k+1} has tz > 0 for a forward motion.
    poses = _poses(motion)
    relative = _relative(poses)
    assert np.all(relative[:, 2, 3] > 0.2 * MOTIONS[motion].step)
    assert np.all(np.abs(relative[:, 2, 3]) > 3 * np.abs(relative[:, 0, 3]))


def test_handheld_shakes_more_than_drive():
    assert _rotation_deg(_relative(_poses("handheld"))).mean() > 3 * _rotation_deg(_relative(_poses("drive"))).mean()


def test_bike_moves_like_the_hand_held_ride():
    """The ride of the bike issue: about 0.3 m and 0.9 degrees per frame at 30 fps, 2.2 degrees
    over three frames; so at 416 pixels across (50.9 degrees) rotation moves the image about
    6.7 pixels a frame, twice the forward step's parallax (3 pixels on a point 10 m ahead, halfway
    to the image's edge)."""
    poses = np.concatenate([_poses("bike", n=300, seed=seed) for seed in range(4)])
    one = _rotation_deg(_relative(poses))
    three = _rotation_deg(_relative(poses, 3))
    assert one.mean() == pytest.approx(0.9, abs=0.1)
    assert three.mean() == pytest.approx(2.2, abs=0.3)
    profile = MOTIONS["bike"]
    assert profile.fps == 30.0 and profile.hfov_deg == 50.9
    focal = 208 / np.tan(np.deg2rad(profile.hfov_deg) / 2)
    rotation_px = focal * np.deg2rad(one.mean())
    parallax_px = 104 * profile.step / 10.0  # x t / Z, x = 104 px from the centre
    assert rotation_px == pytest.approx(6.7, abs=0.8) and 1.5 < rotation_px / parallax_px < 3


def test_fields_of_view_match_the_datasets():
    assert MOTIONS["drive"].hfov_deg == 81.0 and MOTIONS["handheld"].hfov_deg == 50.9 == MOTIONS["bike"].hfov_deg


def test_smooth_noise_is_unit_and_deterministic():
    a = smooth_noise(np.random.default_rng(0), 20000, 5.0)
    assert a.std() == pytest.approx(1.0, abs=0.1)
    np.testing.assert_array_equal(a, smooth_noise(np.random.default_rng(0), 20000, 5.0))
    assert np.corrcoef(a[:-1], a[1:])[0, 1] > 0.9


def test_unknown_motion():
    with pytest.raises(ValueError, match="unknown motion"):
        motion_profile("fly")
