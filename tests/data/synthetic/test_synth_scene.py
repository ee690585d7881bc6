"""Scenes and their route: geometry of the route, determinism, a clear corridor for the camera."""

from __future__ import annotations

import numpy as np
import pytest

from vid2depth.data.synthetic.scene import SCENE_KINDS, TRAVEL_LATERAL, Material, Route, make_scene


class TestRoute:
    def test_lateral_and_arclength_invert_frame_at(self):
        route = Route.random(np.random.default_rng(0), 400.0)
        rng = np.random.default_rng(1)
        s = rng.uniform(0, 400, 200)
        lateral = rng.uniform(-10, 10, 200)  # markings reach 9 m
        x, z, _ = route.frame_at(s, lateral)
        lateral_back, s_back = route.lateral_and_arclength(x, z)
        np.testing.assert_allclose(lateral_back, lateral, atol=5e-3)
        np.testing.assert_allclose(s_back, s, atol=5e-3)

    def test_arclength_is_distance_along_the_curve(self):
        route = Route.random(np.random.default_rng(2), 300.0)
        s = np.linspace(0, 300, 3001)
        x, z, heading = route.frame_at(s)
        steps = np.hypot(np.diff(x), np.diff(z))
        np.testing.assert_allclose(steps, 0.1, rtol=1e-3)
        assert np.abs(np.tan(heading)).max() <= 0.45 + 1e-9  # smooth turns only

    def test_heading_is_the_tangent(self):
        route = Route.random(np.random.default_rng(3), 100.0)
        x, z, heading = route.frame_at(np.array([10.0, 10.01]))
        assert np.arctan2(x[1] - x[0], z[1] - z[0]) == pytest.approx(heading[0], abs=1e-3)


@pytest.mark.parametrize("kind", SCENE_KINDS)
class TestScenes:
    def test_deterministic_given_the_seed(self, kind):
        a = make_scene(kind, np.random.default_rng(5), 100.0)
        b = make_scene(kind, np.random.default_rng(5), 100.0)
        c = make_scene(kind, np.random.default_rng(6), 100.0)
        np.testing.assert_array_equal(a.objects.center, b.objects.center)
        np.testing.assert_array_equal(a.noise.padded, b.noise.padded)
        assert a.objects.center.shape != c.objects.center.shape or not np.allclose(a.objects.center, c.objects.center)

    def test_the_camera_corridor_is_clear(self, kind):
        scene = make_scene(kind, np.random.default_rng(7), 200.0)
        corners = scene.objects.corners  # (N, 8, 3)
        lateral, s = scene.route.lateral_and_arclength(corners[..., 0], corners[..., 2])
        low = (-corners[..., 1].max(axis=1) < 2.5) & (s.max(axis=1) > 0) & (s.min(axis=1) < 200)
        for travel in TRAVEL_LATERAL[kind].values():
            inside = (lateral.min(axis=1) < travel + 0.6) & (lateral.max(axis=1) > travel - 0.6)
            assert not np.any(low & inside), f"{kind}: an object blocks the path at lateral {travel}"

    def test_objects_stand_on_or_in_the_ground(self, kind):
        objects = make_scene(kind, np.random.default_rng(8), 100.0).objects
        assert len(objects) > 50 and np.all(objects.half > 0)
        # Crowns sit on trunks and cabins on car bodies; everything else reaches the ground (y = 0).
        grounded = ~np.isin(objects.material, [Material.FOLIAGE, Material.CAR_CABIN])
        bottom = objects.center[:, 1] + objects.half[:, 1]
        assert np.all(bottom[grounded] >= -1e-5)  # half-extents are float32


def test_unknown_kind():
    with pytest.raises(ValueError, match="unknown scene kind"):
        make_scene("moon", np.random.default_rng(0), 10.0)
