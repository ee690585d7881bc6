"""The renderer: exact depth, registration with the geometry core, anti-aliasing, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vid2depth.data.synthetic.dataset import SynthSettings, render_sequence
from vid2depth.data.synthetic.render import NEAR, Renderer
from vid2depth.data.synthetic.scene import (UNKNOWN_KIND, VEHICLE_KINDS, Material, Route, Scene, ShapeType, Traffic,
                                            _ObjectList, make_street, make_traffic)
from vid2depth.data.synthetic.textures import ValueNoise
from vid2depth.data.synthetic.trajectory import camera_poses, motion_profile, rotation_ry_rx_rz
from vid2depth.geometry.camera import backproject, invert_intrinsics, transform_points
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


def _reprojection_errors(kind: str, motion: str, T_fn, moving_objects: int = 0):
    """Per-pixel errors of warping frame 1 into frame 2 with frame 2's true depth and `T_fn`'s motion.

    Returns the photometric error (H, W), the relative depth error (H, W) (the warped point's
    depth against frame 1's true depth there), the pixels where both are defined, and the
    moving-object mask of frame 2 (all False in a static world).
    """
    settings = SynthSettings(kind=kind, motion=motion, height=64, width=208, moving_objects=moving_objects)
    seq = render_sequence(settings, 3, seed=11)
    src, tgt = (torch.from_numpy(seq.frames[k]).permute(2, 0, 1)[None].float() / 255.0 for k in (1, 2))
    depth = torch.from_numpy(seq.depths[2])[None, None]
    P = torch.from_numpy(seq.poses)
    T_src_tgt = T_fn(P[1], P[2])[None].float()
    K = torch.from_numpy(seq.K)[None].float()
    warped, mask = inverse_warp(src, depth, T_src_tgt, K)
    src_depth, _ = inverse_warp(torch.from_numpy(seq.depths[1])[None, None], depth, T_src_tgt, K)
    moved_z = transform_points(T_src_tgt, backproject(depth, invert_intrinsics(K)))[0, ..., 2]
    valid = (mask[0, 0] > 0) & (depth[0, 0] > 0) & (src_depth[0, 0] > 0)
    assert valid.float().mean() > 0.5
    photometric = (warped - tgt).abs().mean(dim=1)[0]
    geometric = (src_depth[0, 0] - moved_z).abs() / moved_z.clamp(min=1e-3)
    moving = torch.zeros_like(valid) if seq.moving is None else torch.from_numpy(seq.moving[2])
    return photometric, geometric, valid, moving


def _reprojection_error(kind: str, motion: str, T_fn) -> float:
    photometric, _, valid, _ = _reprojection_errors(kind, motion, T_fn)
    error = photometric[valid]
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


def _true_motion(P_src, P_tgt):
    return invert_pose(P_src[None])[0] @ P_tgt


class TestReprojectionWithMovingObjects:
    """The camera's motion explains the static world's pixels, not the moving vehicles'."""

    def test_holds_on_static_pixels_and_fails_on_moving_ones(self):
        photometric, geometric, valid, moving = _reprojection_errors("street", "drive", _true_motion, moving_objects=6)
        static, on_moving = valid & ~moving, valid & moving
        assert on_moving.sum() > 200  # the lead car alone covers several hundred pixels here
        # Static pixels: as in the static world (the same bounds as the test above).
        assert photometric[static].median() < 0.008 and photometric[static].mean() < 0.03
        assert geometric[static].median() < 0.01
        # Moving pixels: the warped point's depth is not where frame 1 saw that vehicle (a lead car
        # stays at the same distance while the camera advances ~1 m, ~10% of its depth).
        assert geometric[on_moving].median() > 0.05
        # On the lead car the colour can still match (an evenly painted rear changes little with a
        # ~10% scale change): that photometric consistency at the wrong depth is the "hole".


def _straight_scene(objects: _ObjectList) -> Scene:
    """A scene on the straight route x = 0 (arclength = z) with the given static objects."""
    rng = np.random.default_rng(0)
    return Scene("street", Route.random(rng, 100.0, max_slope=0.0), objects.freeze(), ValueNoise(rng),
                 np.ones(3, dtype=np.float32), np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52]))


def _street_with_traffic():
    """A 20 m street with 6 vehicles (two of each kind) over 10 frames: scene, traffic, poses, renderer."""
    settings = SynthSettings(height=32, width=104)
    scene = make_street(np.random.default_rng(5), 20.0)
    distances = np.arange(10, dtype=np.float64)
    scene, traffic = make_traffic(np.random.default_rng(1), scene, distances, 1.75, 6)
    poses = camera_poses(scene.route, motion_profile("drive"), distances, 1.75, np.random.default_rng(2))
    return scene, traffic, poses, Renderer(settings.height, settings.width, settings.intrinsics())


def _one_vehicle(arclengths, length=4.0, width=1.8, body=3.0, cabin=0.5, cabin_length=2.0) -> Traffic:
    """One vehicle on the centre line at the given arclength per frame; a body taller than the
    camera's 1.65 m, so from behind only the body's rear face and the cabin's rear face show."""
    frames = len(arclengths)
    return Traffic(np.zeros(1, dtype=int), np.array([arclengths], dtype=np.float64), np.zeros((1, frames)),
                   np.zeros(1), np.ones((1, frames), dtype=bool),
                   np.array([[length, width, body, cabin, cabin_length]]), np.full((1, 3), 0.5, np.float32),
                   np.zeros((1, 2), np.float32))


class TestMovingObjects:
    def test_moving_box_depth_and_mask_are_analytic(self):
        # Camera at the origin, 1.65 m up, looking along the route; the vehicle's centre at
        # z = 10, 12, 14 in frames 0, 1, 2: its body's rear face is the plane z = centre - 2,
        # |x| <= 0.9, height in [0, 3]; its cabin's rear face z = centre - 1, |x| <= 0.81,
        # height in [3, 3.5].
        traffic = _one_vehicle([10.0, 12.0, 14.0])
        scene = _straight_scene(_ObjectList())
        renderer = Renderer(48, 96, K_SMALL)
        d = _rays(K_SMALL, 48, 96, np.eye(3))
        for frame, centre in ((0, 10.0), (2, 14.0)):
            image, depth, moving = renderer.render_with_mask(traffic.scene_at(scene, frame), _pose())
            body_z, cabin_z = centre - 2.0, centre - 1.0

            def regions(margin):
                """Body and cabin pixels, with each face grown by `margin` metres on every side."""
                x_body, h_body = d[..., 0] * body_z, 1.65 - d[..., 1] * body_z
                x_cabin, h_cabin = d[..., 0] * cabin_z, 1.65 - d[..., 1] * cabin_z
                body = (np.abs(x_body) < 0.9 + margin) & (h_body > -margin) & (h_body < 3.0 + margin)
                cabin = (np.abs(x_cabin) < 0.81 + margin) & (h_cabin > 3.0 - margin) & (h_cabin < 3.5 + margin)
                return body, cabin

            on_body, on_cabin = regions(0.0)
            on_cabin &= ~on_body
            # Pixels whose centre ray passes within 1 mm of an edge could go either way in float32.
            grown, shrunk = regions(1e-3), regions(-1e-3)
            near_edge = (grown[0] | grown[1]) & ~(shrunk[0] | shrunk[1])
            assert on_body.sum() > 50 and on_cabin.sum() > 5 and near_edge.sum() < 5
            sure = ~near_edge
            np.testing.assert_array_equal(moving[sure], (on_body | on_cabin)[sure])
            np.testing.assert_allclose(depth[on_body & sure], body_z, rtol=1e-5)
            np.testing.assert_allclose(depth[on_cabin & sure], cabin_z, rtol=1e-5)

    def test_mask_is_exactly_where_the_vehicles_change_the_depth(self):
        # On a real street, rendering each frame with and without the vehicles differs exactly on
        # the masked pixels (the mask is not a dilated or box-shaped approximation).
        scene, traffic, poses, renderer = _street_with_traffic()
        for frame in (0, 9):
            T = poses[frame]
            _, static_depth = renderer.render(scene, T)
            _, depth, moving = renderer.render_with_mask(traffic.scene_at(scene, frame), T)
            assert moving.sum() > 20
            np.testing.assert_array_equal(moving, depth != static_depth)

    def test_labels_tell_each_vehicle_its_kind(self):
        # The label map is the mask with each vehicle's kind on it. On a street with two vehicles of
        # each kind, every kind shows, and a pixel labelled k sees a vehicle of kind k: rendered
        # with only the vehicles of kind k, the pixel still sees one of them, at the same depth.
        scene, traffic, poses, renderer = _street_with_traffic()
        seen = set()
        for frame in (0, 5, 9):
            framed = traffic.scene_at(scene, frame)
            _, depth, labels = renderer.render_with_labels(framed, poses[frame])
            _, _, moving = renderer.render_with_mask(framed, poses[frame])
            np.testing.assert_array_equal(labels != -1, moving)
            assert labels.dtype == np.int8 and set(np.unique(labels)) <= {-1, 0, 1, 2}
            for kind in range(len(VEHICLE_KINDS)):
                alone = dataclasses.replace(traffic, active=traffic.active & (traffic.kind == kind)[:, None])
                _, alone_depth, alone_labels = renderer.render_with_labels(alone.scene_at(scene, frame), poses[frame])
                assert set(np.unique(alone_labels)) <= {-1, kind}
                # Where the full scene sees this kind, the kind alone is seen at the same depth.
                np.testing.assert_array_equal(alone_labels[labels == kind], kind)
                np.testing.assert_array_equal(alone_depth[labels == kind], depth[labels == kind])
            seen.update(np.unique(labels[labels != -1]).tolist())
        assert seen == {0, 1, 2}

    def test_moving_objects_without_kinds_are_labelled_unknown(self):
        traffic = _one_vehicle([10.0])
        framed = dataclasses.replace(traffic.scene_at(_straight_scene(_ObjectList()), 0), moving_kinds=())
        _, _, labels = Renderer(48, 96, K_SMALL).render_with_labels(framed, _pose())
        assert (labels == UNKNOWN_KIND).sum() > 50 and set(np.unique(labels)) == {-1, UNKNOWN_KIND}

    def test_vehicle_kinds_move_as_specified(self):
        scene = make_street(np.random.default_rng(0), 200.0)
        distances = np.cumsum(np.r_[0.0, np.random.default_rng(2).uniform(0.8, 1.2, 199)])
        cleared, traffic = make_traffic(np.random.default_rng(3), scene, distances, 1.75, 6)
        step = distances[-1] / 199
        for i, kind in enumerate(traffic.kind):
            if kind == 0:  # lead: the camera's lane, ahead, at its speed within 3% of a mean step
                assert (traffic.lateral[i] == 1.75).all() and (traffic.arclength[i] - distances > 7.0).all()
                speed_error = np.diff(traffic.arclength[i]) - np.diff(distances)
                assert np.abs(speed_error).max() <= 0.03 * step + 1e-9
            elif kind == 1:  # oncoming: the other lane, towards the camera
                assert (traffic.lateral[i] == -1.75).all() and (np.diff(traffic.arclength[i]) < 0).all()
            else:  # crossing: one arclength, lateral offset sweeping through the road
                assert np.ptp(traffic.arclength[i]) == 0 and (np.diff(traffic.lateral[i]) != 0).all()
        assert len(cleared.objects) < len(scene.objects)  # the crossings' corridors were cleared

    def test_traffic_needs_a_street(self):
        rng = np.random.default_rng(0)
        scene = _scene(_ObjectList(), kind="park")
        with pytest.raises(ValueError, match="street"):
            make_traffic(rng, scene, np.arange(3.0), 0.0, 1)
        with pytest.raises(ValueError, match="street"):
            SynthSettings(kind="park", moving_objects=2)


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
