"""`vid2depth.eval.fuse`: one coloured point cloud of a whole video, checked on hand-computed
scenes (planes seen from known poses, points in known voxels) and on a synthetic world's ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vid2depth.cli import main
from vid2depth.data.synthetic.dataset import load_sequence
from vid2depth.eval.fuse import (
    MAX_DEPTH_PERCENTILE,
    VOXEL_FRACTION,
    fuse_point_cloud,
    scale_aligned_distance,
    write_fused_ply,
)
from vid2depth.eval.pose import chain_trajectory, invert_rigid, pose_vectors_to_matrices
from vid2depth.eval.visualize import read_ply

# A 3x4 camera: pixel (u, v) has the ray ((u - 1.5) / 2, (v - 1) / 2, 1).
K = np.array([[2.0, 0.0, 1.5], [0.0, 2.0, 1.0], [0.0, 0.0, 1.0]])
TINY_VOXEL = 1e-3
"""Far below the spacing of the hand-made points, so that no two of them share a voxel."""


def grey(num_frames: int, height: int, width: int, level: int = 128) -> np.ndarray:
    return np.full((num_frames, height, width, 3), level, dtype=np.uint8)


def rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """`(H, W, 3)` rays ``K^-1 [u, v, 1]``, computed by hand for the tests' zero-skew cameras."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def sorted_rows(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T[::-1])]


class TestPoses:
    def test_translation_puts_both_frames_on_the_plane(self):
        # The plane z = 4 of frame 0. Camera 1 sits at t = (1, 0.5, 1) in frame 0 (ego-motion vector
        # T_0_1 = (1, 0.5, 1, 0, 0, 0), chained), so it sees the plane at depth 4 - 1 = 3.
        t = np.array([1.0, 0.5, 1.0])
        trajectory = chain_trajectory(np.array([[*t, 0.0, 0.0, 0.0]]))
        depths = np.stack([np.full((3, 4), 4.0), np.full((3, 4), 3.0)])
        points, _ = fuse_point_cloud(depths, grey(2, 3, 4), K, trajectory, voxel=TINY_VOXEL, max_depth=10.0)
        expected = np.concatenate([(4.0 * rays(K, 3, 4)).reshape(-1, 3), (3.0 * rays(K, 3, 4) + t).reshape(-1, 3)])
        np.testing.assert_allclose(sorted_rows(points), sorted_rows(expected), atol=1e-6)
        np.testing.assert_allclose(points[:, 2], 4.0, atol=1e-6)
        # The other direction, T_1_0, puts frame 1's points on z = 3 - 1 = 2, off the plane.
        wrong, _ = fuse_point_cloud(depths, grey(2, 3, 4), K, invert_rigid(trajectory), voxel=TINY_VOXEL,
                                    max_depth=10.0)
        assert np.sum(np.abs(wrong[:, 2] - 4.0) > 1.0) == 12

    def test_rotation_by_a_quarter_turn(self):
        # Camera 1 at (0, 0, 2), turned 90 degrees about y: its z axis is frame 0's x axis, so it sees
        # the wall x = 5 of frame 0 at depth 5, and its point (x, y, z) is (z, y, 2 - x) in frame 0.
        T_0_1 = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 2], [0, 0, 0, 1]])
        trajectory = np.stack([np.eye(4), T_0_1])
        depths = np.stack([np.full((3, 4), 5.0), np.full((3, 4), 5.0)])
        points, _ = fuse_point_cloud(depths, grey(2, 3, 4), K, trajectory, voxel=TINY_VOXEL, max_depth=10.0)
        x, y, z = np.moveaxis(5.0 * rays(K, 3, 4), -1, 0)
        expected = np.concatenate([np.stack([x, y, z], -1).reshape(-1, 3), np.stack([z, y, 2 - x], -1).reshape(-1, 3)])
        np.testing.assert_allclose(sorted_rows(points), sorted_rows(expected), atol=1e-6)
        wrong, _ = fuse_point_cloud(depths, grey(2, 3, 4), K, invert_rigid(trajectory), voxel=TINY_VOXEL,
                                    max_depth=10.0)
        assert np.sum(np.abs(wrong[:, 0] - 5.0) < 1.0) == 0  # frame 1 lands on x = -5 + 2, frame 0 on x <= 3

    def test_general_pose_keeps_a_tilted_plane(self):
        # The plane n . p = d of frame 0 seen from camera 1 at T_0_1: the ray r of camera 1 meets it at
        # depth z = (d - n . t) / (n . R r).
        n, d = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0]), 6.0
        T_0_1 = pose_vectors_to_matrices(np.array([[0.3, -0.1, 1.0, 0.05, -0.2, 0.1]]))[0]
        r = rays(K, 3, 4)
        depth_0 = d / (r @ n)
        depth_1 = (d - n @ T_0_1[:3, 3]) / (r @ (T_0_1[:3, :3].T @ n))
        points, _ = fuse_point_cloud(np.stack([depth_0, depth_1]), grey(2, 3, 4), K, np.stack([np.eye(4), T_0_1]),
                                     voxel=TINY_VOXEL, max_depth=100.0)
        assert len(points) == 24
        np.testing.assert_allclose(points @ n, d, atol=1e-6)
        wrong, _ = fuse_point_cloud(np.stack([depth_0, depth_1]), grey(2, 3, 4), K,
                                    np.stack([np.eye(4), invert_rigid(T_0_1)]), voxel=TINY_VOXEL, max_depth=100.0)
        assert np.sum(np.abs(wrong @ n - d) > 0.5) == 12  # measured 0.65 to 3.0


class TestSelection:
    # A 1x2 camera with K = I: pixel u at depth z is the point (u z, 0, z).
    K_UNIT = np.eye(3)

    def test_voxel_means_and_colours(self):
        depths = np.array([[[1.25, 1.5]], [[1.75, 1.25]], [[1.5, 2.5]]])
        images = np.array([[[[10, 20, 30], [0, 0, 0]]], [[[20, 40, 60], [100, 50, 4]]], [[[0, 0, 5], [9, 9, 9]]]],
                          dtype=np.uint8)
        points, colours = fuse_point_cloud(depths, images, self.K_UNIT, np.tile(np.eye(4), (3, 1, 1)), voxel=1.0,
                                           max_depth=10.0)
        # Voxel (0, 0, 1) holds pixel 0 of every frame (z = 1.25, 1.75, 1.5), voxel (1, 0, 1) pixel 1 of
        # frames 0 and 1, voxel (2, 0, 2) pixel 1 of frame 2; they come in the order of their keys (x first).
        # Mean colours are rounded: blue (30 + 60 + 5) / 3 = 31.67 -> 32.
        np.testing.assert_allclose(points, [[0, 0, 1.5], [1.375, 0, 1.375], [2.5, 0, 2.5]], atol=1e-12)
        np.testing.assert_array_equal(colours, [[10, 20, 32], [50, 25, 2], [9, 9, 9]])
        assert colours.dtype == np.uint8

    def test_default_voxel_is_a_fraction_of_the_median_depth(self):
        depths = np.stack([np.linspace(1.0, 3.0, 12).reshape(3, 4)])
        images = np.random.default_rng(0).integers(0, 256, (1, 3, 4, 3), dtype=np.uint8)
        default = fuse_point_cloud(depths, images, K, np.eye(4)[None], max_depth=10.0)
        explicit = fuse_point_cloud(depths, images, K, np.eye(4)[None], voxel=VOXEL_FRACTION * np.median(depths),
                                    max_depth=10.0)
        for got, want in zip(default, explicit):
            np.testing.assert_array_equal(got, want)

    def test_far_and_invalid_depth_is_dropped(self):
        depths = np.array([[[1.0, 2.0, 3.0, 100.0]]])
        keep = fuse_point_cloud(depths, grey(1, 1, 4), self.K_UNIT, np.eye(4)[None], voxel=TINY_VOXEL)[0]
        # The default cut, the 95th percentile of (1, 2, 3, 100), is 3 + 0.85 * 97 = 85.45.
        assert MAX_DEPTH_PERCENTILE == 95.0
        np.testing.assert_allclose(keep[:, 2], [1.0, 2.0, 3.0])
        cut = fuse_point_cloud(depths, grey(1, 1, 4), self.K_UNIT, np.eye(4)[None], voxel=TINY_VOXEL, max_depth=2.0)[0]
        np.testing.assert_allclose(cut[:, 2], [1.0, 2.0])
        invalid = np.array([[[np.nan, np.inf, 0.0, -1.0, 2.0]]])
        only = fuse_point_cloud(invalid, grey(1, 1, 5), self.K_UNIT, np.eye(4)[None], voxel=TINY_VOXEL)[0]
        np.testing.assert_allclose(only, [[8.0, 0.0, 2.0]])

    def test_every_kth_frame(self):
        depths = np.arange(1.0, 6.0)[:, None, None] * np.ones((5, 1, 1))  # frame k at depth k + 1
        points = fuse_point_cloud(depths, grey(5, 1, 1), self.K_UNIT, np.tile(np.eye(4), (5, 1, 1)), every=2,
                                  voxel=TINY_VOXEL, max_depth=10.0)[0]
        np.testing.assert_allclose(points[:, 2], [1.0, 3.0, 5.0])

    def test_max_points_is_a_deterministic_subset(self):
        depths = np.linspace(1.0, 2.0, 200).reshape(1, 1, 200)
        images = np.random.default_rng(1).integers(0, 256, (1, 1, 200, 3), dtype=np.uint8)
        args = (depths, images, self.K_UNIT, np.eye(4)[None])
        everything, all_colours = fuse_point_cloud(*args, voxel=TINY_VOXEL, max_depth=10.0)
        assert len(everything) == 200
        capped, colours = fuse_point_cloud(*args, voxel=TINY_VOXEL, max_depth=10.0, max_points=30)
        assert len(capped) == 30
        again = fuse_point_cloud(*args, voxel=TINY_VOXEL, max_depth=10.0, max_points=30)
        np.testing.assert_array_equal(capped, again[0])
        np.testing.assert_array_equal(colours, again[1])
        index = np.searchsorted(everything[:, 2], capped[:, 2])  # z grows with u, and so do the keys
        np.testing.assert_array_equal(everything[index], capped)
        np.testing.assert_array_equal(all_colours[index], colours)
        assert np.all(np.diff(index) > 0)

    @pytest.mark.parametrize(
        ("change", "message"),
        [
            ({"depths": np.ones((3, 4))}, r"depths must have shape \(F, H, W\), got \(3, 4\)"),
            ({"images": grey(2, 3, 5)}, r"images must have shape .* got \(2, 3, 5, 3\)"),
            ({"images": grey(2, 3, 4).astype(np.float32)}, "images must be uint8 RGB, got float32"),
            ({"trajectory": np.tile(np.eye(4), (3, 1, 1))}, "trajectory has 3 poses for 2 depth maps"),
            ({"trajectory": np.tile(np.eye(3), (2, 1, 1))}, r"trajectory must have shape \(F, 4, 4\)"),
            ({"K": np.eye(4)}, r"K must have shape \(3, 3\), got \(4, 4\)"),
            ({"every": 0}, "every must be an integer >= 1, got 0"),
            ({"voxel": 0.0}, "voxel must be > 0, got 0.0"),
            ({"voxel": -0.5}, "voxel must be > 0, got -0.5"),
            ({"max_depth": -1.0}, "max_depth must be > 0, got -1.0"),
            ({"max_points": 0}, "max_points must be an integer >= 1, got 0"),
            ({"depths": np.zeros((2, 3, 4))}, r"no finite positive depth in the fused frames \[0, 1\]"),
        ],
    )
    def test_bad_inputs(self, change, message):
        arguments = {"depths": np.ones((2, 3, 4)), "images": grey(2, 3, 4), "K": K,
                     "trajectory": np.tile(np.eye(4), (2, 1, 1))}
        with pytest.raises(ValueError, match=message):
            fuse_point_cloud(**{**arguments, **change})


def test_write_fused_ply_round_trip(tmp_path):
    points = np.array([[0.0, 0.0, 1.0], [1.5, -2.0, 3.0]])
    colours = np.array([[255, 0, 0], [0, 10, 20]], dtype=np.uint8)
    write_fused_ply(tmp_path / "cloud.ply", points, colours)
    back, back_colours = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_array_equal(back, points.astype(np.float32))
    np.testing.assert_array_equal(back_colours, colours)
    with pytest.raises(ValueError, match="colours must be uint8 RGB, got float64"):
        write_fused_ply(tmp_path / "bad.ply", points, colours / 255.0)


class TestScaleAlignedDistance:
    def test_a_scaled_copy_is_at_distance_zero(self):
        reference = np.random.default_rng(2).normal(size=(300, 3)) + [0.0, 0.0, 5.0]
        assert scale_aligned_distance(reference / 3.0, reference) == pytest.approx(0.0, abs=1e-9)

    def test_the_search_finds_the_scale_that_the_first_guess_misses(self):
        # The cloud sees only the middle of the reference wall (x in [0, 4] of [-20, 20]) at half its
        # size, so the ratio of median distances to the origin (2.77) is off; the search finds 2.
        x, y = np.meshgrid(np.linspace(-20.0, 20.0, 161), np.linspace(-1.0, 1.0, 9))
        reference = np.stack([x.ravel(), y.ravel(), np.full(x.size, 10.0)], axis=1)
        part = reference[(reference[:, 0] >= 0) & (reference[:, 0] <= 4)] / 2.0
        guess = np.median(np.linalg.norm(reference, axis=1)) / np.median(np.linalg.norm(part, axis=1))
        assert guess > 2.5
        assert scale_aligned_distance(part, reference) < 1e-3

    def test_an_offset_cloud_is_not_at_distance_zero(self):
        reference = np.random.default_rng(3).uniform(-1.0, 1.0, size=(400, 3)) + [0.0, 0.0, 5.0]
        assert scale_aligned_distance(reference + [0.5, 0.0, 0.0], reference) > 0.1

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
            scale_aligned_distance(np.ones((4, 2)), np.ones((4, 3)))
        with pytest.raises(ValueError, match="points are all at the origin"):
            scale_aligned_distance(np.zeros((4, 3)), np.ones((4, 3)))


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """Ground truth of an 8-frame synthetic drive at 48x160, read back from `vid2depth synth`'s files."""
    out = tmp_path_factory.mktemp("synth") / "data"
    assert main(["synth", "--out", str(out), "--motion", "drive", "--scenes", "1", "--val-scenes", "1",
                 "--test-scenes", "0", "--frames", "8", "--height", "48", "--width", "160"]) == 0
    return load_sequence(out / "sequences" / "train_000")


class TestSyntheticWorld:
    def test_frames_agree_in_the_first_camera(self, drive):
        # Each frame alone at the default voxel, against frame 0 alone. The ground truth is exact, so the
        # distances are the sampling's: a pixel at the median depth (14.8 m, fx = 93.7 px) spans 0.16 m
        # and the default voxel is 0.15 m. Measured 0.12 m (frame 1) to 0.18 m (frame 7); 0.25 m is the
        # bound. The inverse poses (the wrong direction) give 0.3 m at frame 1, 1.1 m and more from frame 4.
        frame_0 = cKDTree(fuse_point_cloud(drive.depths[:1], drive.frames[:1], drive.K, drive.poses[:1])[0])
        for k in range(1, len(drive.poses)):
            frame = slice(k, k + 1)
            points = fuse_point_cloud(drive.depths[frame], drive.frames[frame], drive.K, drive.poses[frame])[0]
            assert np.median(frame_0.query(points)[0]) < 0.25, k
            if k >= 4:
                wrong = fuse_point_cloud(drive.depths[frame], drive.frames[frame], drive.K,
                                         invert_rigid(drive.poses[frame]))[0]
                assert np.median(frame_0.query(wrong)[0]) > 0.5, k

    def test_twice_the_depth_and_motion_is_the_truth_after_one_scale(self, drive):
        truth, colours = fuse_point_cloud(drive.depths, drive.frames, drive.K, drive.poses)
        doubled = drive.poses.copy()
        doubled[:, :3, 3] *= 2.0
        points, doubled_colours = fuse_point_cloud(2.0 * drive.depths, drive.frames, drive.K, doubled)
        # Every default (far cut, voxel) scales with the depth, so the cloud is exactly twice the truth.
        np.testing.assert_allclose(points, 2.0 * truth, rtol=1e-12)
        np.testing.assert_array_equal(doubled_colours, colours)
        assert scale_aligned_distance(points, truth) == pytest.approx(0.0, abs=1e-9)
