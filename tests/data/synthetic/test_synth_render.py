"""The renderer: exact depth, registration with the geometry core, anti-aliasing, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vid2depth.data.synthetic.dataset import SynthSettings, render_sequence
from vid2depth.data.synthetic.render import NEAR, Renderer
from vid2depth.data.synthetic.scene import Material, Route, Scene, ShapeType, _ObjectList
from vid2depth.data.synthetic.textures import ValueNoise
from vid2depth.data.synthetic.trajectory import rotation_ry_rx_rz
from vid2depth.geometry.pose import invert_pose
from vid2depth.geometry.warp import inverse_warp


def _scene(objects: _ObjectList, kind: str = "street") -> Scene:
    rng = np.random.default_rng(0)
    return Scene(kind, Route.random(rng, 100.0), objects.freeze(), ValueNoise(rng),
                 np.ones(3, dtype=np.float32), np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52]))


def _pose(yaw_deg: float = 0.0, pitch_deg: float = 0.0, position=(0.0, -1.65, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_ry_rx_rz(np.deg2rad([yaw_deg]), np.deg2rad([pitch_deg]), np.zeros(1))[0]
    T[:3, 3] = position
    return T


def _rays(K: np.ndarray, height: int, width: int, R: np.ndarray) -> np.ndarray:
    """World directions (H, W, 3) of the pixel-centre rays, with camera z = 1 (float64)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return cam @ R.T


K_SMALL = SynthSettings(height=48, width=96).intrinsics()


class TestDepth:
    def test_ground_plane_depth_is_analytic(self):
        renderer = Renderer(48, 96, K_SMALL)
        T = _pose(yaw_deg=17.0, pitch_deg=-8.0)
        _, depth = renderer.render(_scene(_ObjectList()), T)
        d = _rays(K_SMALL, 48, 96, T[:3, :3])
        with np.errstate(divide="ignore"):
            expected = np.where(d[..., 1] > 0, 1.65 / d[..., 1], 0.0)  # ground y = 0, camera 1.65 m above
        expected[expected > 250.0] = 0.0
        assert (depth == 0).any() and (depth > 0).any()  # sky above the horizon, ground below
        np.testing.assert_allclose(depth, expected, rtol=1e-5, atol=1e-5)

    def test_rotated_wall_depth_is_analytic(self):
        objects = _ObjectList()
        # A wall 50 m wide and 20 m tall whose front face is the plane z = 19.5.
        objects.add(ShapeType.BOX, 0.0, -10.0, 20.0, (25.0, 10.0, 0.5), 0.0, Material.PLASTER, (0.8, 0.8, 0.8),
                    (3.0, 3.0, 0.5, 0.5))
        renderer = Renderer(48, 96, K_SMALL)
        T = _pose(yaw_deg=25.0, pitch_deg=4.0, position=(1.0, -1.65, 2.0))
        _, depth = renderer.render(_scene(objects), T)
        d = _rays(K_SMALL, 48, 96, T[:3, :3])
        t_wall = (19.5 - 2.0) / d[..., 2]
        hit = t_wall[..., None] * d + T[:3, 3]
        on_wall = (np.abs(hit[..., 0]) < 25.0) & (hit[..., 1] < 0.0) & (hit[..., 1] > -20.0)
        with np.errstate(divide="ignore"):
            t_ground = np.where(d[..., 1] > 0, 1.65 / d[..., 1], np.inf)
        expected = np.where(on_wall & (t_wall < t_ground), t_wall, np.where(np.isfinite(t_ground), t_ground, 0.0))
        assert on_wall.mean() > 0.3
        np.testing.assert_allclose(depth, expected, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("shape", [ShapeType.SPHERE, ShapeType.CYLINDER])
    def test_round_shape_depth_on_the_optical_axis(self, shape):
        objects = _ObjectList()
        objects.add(shape, 0.0, -1.65, 8.0, (1.5, 1.5, 1.5), 0.0, Material.FOLIAGE, (0.2, 0.4, 0.1))
        K = SynthSettings(height=49, width=97).intrinsics()  # odd size: a pixel centre on the axis
        _, depth = Renderer(49, 97, K).render(_scene(objects), _pose())
        assert depth[24, 48] == pytest.approx(6.5, rel=1e-6)
        # Off axis, the z-depth of a sphere hit follows from the ray-sphere quadratic.
        if shape == ShapeType.SPHERE:
            xn = (52 - K[0, 2]) / K[0, 0]
            a, b, c = xn**2 + 1.0, 8.0, 64.0 - 1.5**2
            assert depth[24, 52] == pytest.approx((b - np.sqrt(b * b - a * c)) / a, rel=1e-5)

    def test_depth_is_z_not_ray_length(self):
        # Every pixel sees the same plane z = 10 m: z-depth is constant while ray length is not.
        objects = _ObjectList()
        objects.add(ShapeType.BOX, 0.0, 0.0, 10.5, (40.0, 40.0, 0.5), 0.0, Material.PLASTER, (0.7, 0.7, 0.7),
                    (3.0, 3.0, 0.5, 0.5))
        _, depth = Renderer(32, 64, SynthSettings(height=32, width=64).intrinsics()).render(
            _scene(objects), _pose(position=(0.0, -5.0, 0.0)))
        assert depth.min() == pytest.approx(10.0, rel=1e-6) and depth.max() == pytest.approx(10.0, rel=1e-6)


class TestCulling:
    """Screen-rectangle culling, near-plane clipping and occlusion batches change nothing."""

    @pytest.mark.parametrize("kind,motion", [("street", "drive"), ("park", "handheld")])
    def test_depth_matches_brute_force(self, kind, motion):
        from vid2depth.data.synthetic.render import _directions, _ground_hits, _intersect
        from vid2depth.data.synthetic.scene import TRAVEL_LATERAL, make_scene
        from vid2depth.data.synthetic.trajectory import MOTIONS, camera_poses, travel_distances

        rng = np.random.default_rng(4)
        distances = travel_distances(MOTIONS[motion], 6, rng)
        scene = make_scene(kind, rng, float(distances[-1]))
        poses = camera_poses(scene.route, MOTIONS[motion], distances, TRAVEL_LATERAL[kind][motion], rng)
        K = SynthSettings(motion=motion, height=24, width=80).intrinsics()
        renderer = Renderer(24, 80, K)
        for T in poses[::2]:
            _, depth = renderer.render(scene, T)
            dirs = _directions(T[:3, :3], renderer._xn_flat, renderer._yn_flat)  # the renderer's own rays
            t, _ = _ground_hits(T[:3, 3], dirs)
            n = len(scene.objects)  # every object against every ray, in object order
            slot = np.repeat(np.arange(n), len(dirs))
            ray = np.tile(np.arange(len(dirs)), n)
            t_all = _intersect(scene, T[:3, 3], np.arange(n), slot, np.ascontiguousarray(dirs.T)[:, ray])
            np.minimum.at(t, ray, t_all)
            expected = np.where(np.isfinite(t), t, 0.0).reshape(24, 80)
            np.testing.assert_array_equal(depth, expected)

    def test_wall_reaching_behind_the_camera_is_drawn(self):
        # A wall beside the camera from 20 m behind to 20 m ahead: its bounding box straddles the
        # near plane, so only its clipped part may be projected to find its screen rectangle.
        objects = _ObjectList()
        objects.add(ShapeType.BOX, 3.5, -5.0, 0.0, (0.5, 5.0, 20.0), 0.0, Material.PLASTER, (0.8, 0.8, 0.8),
                    (3.0, 3.0, 0.5, 0.5))
        renderer = Renderer(48, 96, K_SMALL)
        _, depth = renderer.render(_scene(objects), _pose())
        d = _rays(K_SMALL, 48, 96, np.eye(3))
        t_wall = 3.0 / d[..., 0]  # the wall's face is the plane x = 3
        hit = t_wall[..., None] * d + np.array([0.0, -1.65, 0.0])
        on_wall = (d[..., 0] > 0) & (hit[..., 1] > -10) & (hit[..., 2] < 20) & (t_wall > 0)
        with np.errstate(divide="ignore"):
            t_ground = np.where(d[..., 1] > 0, 1.65 / d[..., 1], np.inf)
        expected = np.where(on_wall & (t_wall < t_ground), t_wall, np.where(np.isfinite(t_ground), t_ground, 0.0))
        assert (on_wall & (t_wall < t_ground)).mean() > 0.2
        np.testing.assert_allclose(depth, expected, rtol=1e-5)


class TestImage:
    def test_range_dtype_and_shape(self):
        seq = render_sequence(SynthSettings(kind="street", height=32, width=64), 2, seed=3)
        assert seq.frames.shape == (2, 32, 64, 3) and seq.frames.dtype == np.uint8
        assert seq.depths.shape == (2, 32, 64) and seq.depths.dtype == np.float32
        assert seq.frames.std() > 10  # textured, not flat

    @pytest.mark.parametrize("edge,left,right", [(47.25, 0.75, 0.0), (47.75, 1.0, 0.25)])
    def test_antialiasing_filter_is_centred_on_the_pixel(self, monkeypatch, edge, left, right):
        # A white wall ends at u = `edge` in front of a black one. Pixel 47 has its centre at 47
        # and corners at 46.5 and 47.5, pixel 48 at 48 and 47.5 / 48.5; the filter weighs the
        # centre 1/2 and each corner 1/8, so the wall's coverage of each pixel is known exactly.
        monkeypatch.setattr("vid2depth.data.synthetic.render.object_albedo",
                            lambda scene, hits: scene.objects.color[hits.index])
        K = SynthSettings(height=32, width=96).intrinsics()
        x_edge = 10.0 * (edge - K[0, 2]) / K[0, 0]  # world x of the edge on the plane z = 10
        objects = _ObjectList()
        objects.add(ShapeType.BOX, x_edge - 50.0, -20.0, 10.5, (50.0, 50.0, 0.5), 0.0, Material.METAL, (1.0, 1.0, 1.0))
        objects.add(ShapeType.BOX, 0.0, -20.0, 30.5, (200.0, 200.0, 0.5), 0.0, Material.METAL, (0.0, 0.0, 0.0))
        image, depth = Renderer(32, 96, K).render(_scene(objects), _pose(position=(0.0, -20.0, 0.0)))
        coverage = image[..., 0] / image[:, 10:11, 0]  # the wall is evenly lit
        np.testing.assert_allclose(coverage[:, 47], left, atol=1e-5)
        np.testing.assert_allclose(coverage[:, 48], right, atol=1e-5)
        assert (coverage[:, :47] == 1).all() and (coverage[:, 49:] == 0).all()
        np.testing.assert_allclose(depth[:, :48], 10.0, rtol=1e-6)  # depth from the centre ray only
        np.testing.assert_allclose(depth[:, 48:], 30.0, rtol=1e-6)


def _reprojection_error(kind: str, motion: str, T_fn) -> float:
    settings = SynthSettings(kind=kind, motion=motion, height=64, width=208)
    seq = render_sequence(settings, 3, seed=11)
    src, tgt = (torch.from_numpy(seq.frames[k]).permute(2, 0, 1)[None].float() / 255.0 for k in (1, 2))
    depth = torch.from_numpy(seq.depths[2])[None, None]
    P = torch.from_numpy(seq.poses)
    T_src_tgt = T_fn(P[1], P[2])[None]
    K = torch.from_numpy(seq.K)[None]
    warped, mask = inverse_warp(src, depth, T_src_tgt.float(), K.float())
    valid = (mask[0, 0] > 0) & (depth[0, 0] > 0)
    assert valid.float().mean() > 0.5
    error = (warped - tgt).abs().mean(dim=1)[0][valid]
    return error.median().item(), error.mean().item()


class TestReprojection:
    """Warping frame t-1 into frame t with the true depth and pose reproduces frame t."""

    @pytest.mark.parametrize("kind,motion", [("street", "drive"), ("park", "handheld")])
    def test_true_geometry_reproduces_the_next_frame(self, kind, motion):
        median, mean = _reprojection_error(kind, motion, lambda P_src, P_tgt: invert_pose(P_src[None])[0] @ P_tgt)
        # Most pixels match to about a grey level; the mean includes occlusions and the
        # resampling error of fine texture.
        assert median < 0.008
        assert mean < 0.03

    def test_wrong_pose_direction_does_not(self):
        # The same warp with the inverse motion must fail: the test above can tell conventions apart.
        median, mean = _reprojection_error("street", "drive", lambda P_src, P_tgt: invert_pose(P_tgt[None])[0] @ P_src)
        assert median > 0.02 and mean > 0.05


class TestBadInput:
    def test_bad_intrinsics(self):
        with pytest.raises(ValueError, match="focal"):
            Renderer(8, 8, np.diag([0.0, 1.0, 1.0]))
        with pytest.raises(ValueError, match="3x3"):
            Renderer(8, 8, np.eye(4))

    def test_bad_size_and_pose(self):
        with pytest.raises(ValueError, match="positive"):
            Renderer(0, 8, K_SMALL)
        with pytest.raises(ValueError, match="4x4"):
            Renderer(48, 96, K_SMALL).render(_scene(_ObjectList()), np.eye(3))

    def test_near_plane_constant_is_small(self):
        assert 0 < NEAR < 0.5
