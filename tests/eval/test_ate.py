import math

import numpy as np
import pytest
import torch

from vid2depth.data.format import read_kitti_poses, write_kitti_poses
from vid2depth.eval.pose import (
    ate_over_snippets,
    chain_trajectory,
    format_ate,
    invert_rigid,
    pose_vectors_to_matrices,
    read_tum_trajectory,
    relative_to_first,
    rotation_angle_deg,
    snippet_ate,
    snippet_starts,
    translation_angle_deg,
    travel_direction_deg,
    true_snippet_motions,
    vehicle_chord,
    vehicle_floors,
    write_tum_trajectory,
)
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.models.pose_net import vehicle_motion


def random_trajectory(n, seed=0):
    rng = np.random.default_rng(seed)
    vectors = np.concatenate([rng.normal(0, 0.5, (n - 1, 3)) + [0, 0, 1], rng.normal(0, 0.05, (n - 1, 3))], 1)
    world = np.eye(4)
    world[:3, 3] = [3.0, -1.0, 7.0]
    return world[None] @ chain_trajectory(vectors)


class TestTransforms:
    def test_vectors_match_geometry_core(self):
        vec = torch.tensor([[0.1, -0.2, 0.3, 0.4, -0.5, 0.6], [1, 2, 3, -0.1, 0.2, 3.0]], dtype=torch.float64)
        np.testing.assert_allclose(pose_vectors_to_matrices(vec.numpy()), pose_vec_to_mat(vec).numpy(), atol=1e-12)

    def test_invert(self):
        T = random_trajectory(5)
        np.testing.assert_allclose(invert_rigid(T) @ T, np.tile(np.eye(4), (5, 1, 1)), atol=1e-12)

    def test_chain_hand_computed(self):
        step = np.eye(4)
        step[:3, 3] = [0, 0, 1]
        turn = pose_vectors_to_matrices(np.array([[0, 0, 0, 0, math.pi / 2, 0]]))[0]
        poses = chain_trajectory(np.stack([step, turn, step]))
        np.testing.assert_allclose(poses[0], np.eye(4))
        np.testing.assert_allclose(poses[2][:3, 3], [0, 0, 1])
        # after a 90 degree turn about y, the camera's forward z is the world's +x
        np.testing.assert_allclose(poses[3][:3, 3], [1, 0, 1], atol=1e-12)

    def test_chain_inverts_relative_motion(self):
        gt = random_trajectory(6)
        motions = invert_rigid(gt[:-1]) @ gt[1:]  # T_k_{k+1} = inv(P_k) P_{k+1}
        np.testing.assert_allclose(chain_trajectory(motions), relative_to_first(gt), atol=1e-10)

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="egomotion"):
            chain_trajectory(np.zeros((3, 3, 3)))
        with pytest.raises(ValueError, match="non-finite"):
            chain_trajectory(np.full((2, 4, 4), np.nan))


class TestATE:
    def test_scaled_copy_is_zero(self):
        gt = np.array([[0, 0, 0], [0.1, 0, 1.0], [0.3, 0.1, 2.2]])
        m = snippet_ate(gt, gt * 0.02)
        assert m["ate_sfmlearner"] == pytest.approx(0, abs=1e-12)
        assert m["ate_rmse"] == pytest.approx(0, abs=1e-12)
        assert m["scale"] == pytest.approx(50)

    def test_offset_first_frame_aligned(self):
        gt = np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]])
        m = snippet_ate(gt, gt + [5, 5, 5])
        assert m["ate_sfmlearner"] == pytest.approx(0, abs=1e-12)

    def test_hand_computed(self):
        gt = np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]])
        pred = np.array([[0, 0, 0], [1.0, 0, 0], [0, 0, 2.0]])
        # scale = sum(gt*pred)/sum(pred^2) = 4 / 5; errors: 0, (0.8, 0, -1), (0, 0, -0.4)
        sq = 0.64 + 1 + 0.16
        m = snippet_ate(gt, pred)
        assert m["scale"] == pytest.approx(0.8)
        assert m["ate_sfmlearner"] == pytest.approx(math.sqrt(sq) / 3)
        assert m["ate_rmse"] == pytest.approx(math.sqrt(sq / 3))

    def test_no_predicted_motion_is_scored_as_is(self):
        gt = np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0]])
        m = snippet_ate(gt, np.zeros((3, 3)))
        assert m["scale"] == 1.0
        assert m["ate_sfmlearner"] == pytest.approx(math.sqrt(5) / 3)

    def test_over_snippets_scaled_truth_is_zero(self):
        gt = random_trajectory(8)
        starts = snippet_starts(8, 3)
        snippets = np.stack([relative_to_first(gt[s : s + 3]) for s in starts])
        snippets[:, :, :3, 3] *= 0.1 * np.arange(1, len(starts) + 1)[:, None, None]  # a scale per snippet
        r = ate_over_snippets(gt, snippets)
        assert r["num_snippets"] == 6 and r["seq_length"] == 3
        assert r["ate_sfmlearner"]["mean"] == pytest.approx(0, abs=1e-10)
        assert r["ate_rmse"]["std"] == pytest.approx(0, abs=1e-10)
        assert "paper Table 2" in format_ate({"09": r})

    def test_over_snippets_mean_std(self):
        gt = random_trajectory(5, seed=3)
        snippets = np.stack([relative_to_first(gt[s : s + 3]) for s in snippet_starts(5, 3)])
        snippets[1, 1, :3, 3] += [0.3, 0.0, 0.0]
        r = ate_over_snippets(gt, snippets)
        per = [
            snippet_ate(relative_to_first(gt[s : s + 3])[:, :3, 3], snippets[i, :, :3, 3])["ate_sfmlearner"]
            for i, s in enumerate(range(3))
        ]
        assert per[0] == pytest.approx(0, abs=1e-10) and per[1] > 0
        assert r["ate_sfmlearner"]["mean"] == pytest.approx(np.mean(per))
        assert r["ate_sfmlearner"]["std"] == pytest.approx(np.std(per))

    def test_wrong_snippet_count(self):
        gt = random_trajectory(6)
        with pytest.raises(ValueError, match="has 4"):
            ate_over_snippets(gt, np.tile(np.eye(4), (3, 3, 1, 1)))
        with pytest.raises(ValueError, match="no snippet"):
            snippet_starts(2, 3)


class TestTrajectoryFiles:
    def test_kitti_round_trip(self, tmp_path):
        poses = random_trajectory(4)
        write_kitti_poses(tmp_path / "t.txt", poses)
        lines = (tmp_path / "t.txt").read_text().splitlines()
        assert len(lines) == 4 and all(len(line.split()) == 12 for line in lines)
        np.testing.assert_allclose(read_kitti_poses(tmp_path / "t.txt"), poses, atol=1e-8)

    def test_tum_round_trip(self, tmp_path):
        poses = random_trajectory(4)
        write_tum_trajectory(tmp_path / "t.tum", poses, [0.0, 0.1, 0.2, 0.3])
        first = (tmp_path / "t.tum").read_text().splitlines()[0].split()
        assert [float(x) for x in first] == pytest.approx([0, 3, -1, 7, 0, 0, 0, 1])  # identity: qw = 1
        times, back = read_tum_trajectory(tmp_path / "t.tum")
        np.testing.assert_allclose(times, [0, 0.1, 0.2, 0.3])
        np.testing.assert_allclose(back, poses, atol=1e-7)

    def test_bad_files(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="missing.txt"):
            read_tum_trajectory(tmp_path / "missing.txt")
        (tmp_path / "bad.txt").write_text("# t x y z qx qy qz qw\n1 2 3\n")
        with pytest.raises(ValueError, match="bad.txt:2"):
            read_tum_trajectory(tmp_path / "bad.txt")
        with pytest.raises(ValueError, match="2 timestamps for 4 poses"):
            write_tum_trajectory(tmp_path / "t.tum", random_trajectory(4), [0.0, 1.0])


def test_rotation_and_translation_angles_by_hand():
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    about_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R = np.stack([np.eye(3), about_z, about_z.T @ about_z])
    np.testing.assert_allclose(rotation_angle_deg(R), [0.0, 30.0, 0.0], atol=1e-6)
    # The error of a prediction turned 30 degrees too far, as R_pred^T R_true.
    np.testing.assert_allclose(rotation_angle_deg(about_z.T @ np.eye(3)), 30.0, atol=1e-6)
    t_pred = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, 0.0]])
    t_true = np.array([[2.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(translation_angle_deg(t_pred, t_true), [0.0, 45.0, 180.0, 90.0], atol=1e-6)


def _drive(step: np.ndarray, frames: int = 8) -> np.ndarray:
    """Camera-to-world poses of a camera that moves by the same `step` (6-vector or 4x4) every frame."""
    step = pose_vectors_to_matrices(np.asarray(step, dtype=np.float64)[None])[0] if np.ndim(step) == 1 else step
    return chain_trajectory(np.repeat(step[None], frames - 1, axis=0))


def test_true_snippet_motions_are_each_snippets_steps():
    poses = random_trajectory(7, seed=3)
    motions = true_snippet_motions(poses, 3)
    assert motions.shape == (5, 2, 4, 4)
    np.testing.assert_allclose(motions[2, 1], invert_rigid(poses[3]) @ poses[4], atol=1e-12)
    np.testing.assert_allclose(chain_trajectory(motions[4])[2], relative_to_first(poses[4:7])[2], atol=1e-12)


def test_vehicle_chord_is_the_networks_vehicle_motion():
    """The chord bisects the headings (a quarter turn: 45 degrees), and it is the direction that
    `pose_net.vehicle_motion` gives a motion with no offset."""
    quarter = pose_vectors_to_matrices(np.array([[0, 0, 0, 0, math.pi / 2, 0]]))[0, :3, :3]
    np.testing.assert_allclose(vehicle_chord(quarter), [math.sqrt(0.5), 0, math.sqrt(0.5)], atol=1e-12)
    vec = torch.tensor([[0.0, 0.0, 0.7, 0.01, -0.04, 0.02]], dtype=torch.float64)
    motion = pose_vectors_to_matrices(vehicle_motion(vec).numpy())[0]
    np.testing.assert_allclose(motion[:3, 3], 0.7 * vehicle_chord(motion[:3, :3]), atol=1e-12)


def test_vehicle_floors_of_a_car_on_an_arc_are_zero():
    """A camera that drives along the chord of its turn at one speed: the vehicle model is exact."""
    vec = torch.tensor([[0.0, 0.0, 0.9, 0.0, 0.03, 0.0]], dtype=torch.float64)
    poses = _drive(vehicle_motion(vec).numpy()[0])
    assert vehicle_floors(poses, 3) == pytest.approx({"none": 0, "vertical": 0, "both": 0}, abs=1e-12)
    assert travel_direction_deg(poses)[1] == pytest.approx(0, abs=1e-9)


@pytest.mark.parametrize("yaw, pitch", [(0.0, 3.0), (-2.0, 0.0), (1.5, -4.0)])
def test_vehicle_floors_of_a_mounted_camera_by_hand(yaw, pitch):
    """A straight drive whose travel is `yaw` right and `pitch` up of the optical axis (a camera
    turned and pitched on its car) at d = 0.8 a frame. Along the axis (no offset) every 3-frame
    snippet's scale-aligned error is d sin(angle) at frame 1 and 2 d sin(angle) at frame 2, so its
    ATE is d sin(angle) sqrt(5) / 3; the vertical offset leaves the sideways part of it, both
    offsets only an error of second order (they are added to the unit chord)."""
    d = 0.8
    a, b = math.radians(yaw), math.radians(pitch)
    direction = np.array([math.sin(a) * math.cos(b), -math.sin(b), math.cos(a) * math.cos(b)])
    poses = _drive(np.array([*(d * direction), 0, 0, 0]))
    assert travel_direction_deg(poses) == pytest.approx((yaw, pitch), abs=1e-9)
    floors = vehicle_floors(poses, 3)

    def ate(predicted):  # of a snippet whose direction is `predicted` instead of the truth
        angle = math.atan2(np.linalg.norm(np.cross(predicted, direction)), np.dot(predicted, direction))
        return d * math.sin(angle) * math.sqrt(5) / 3

    assert floors["none"] == pytest.approx(ate(np.array([0.0, 0.0, 1.0])), rel=1e-9)
    # The vertical offset is added to the unit chord: (0, y, 1), which leaves the sideways part
    # (and a pitch error of second order).
    assert floors["vertical"] == pytest.approx(ate(np.array([0.0, direction[1], 1.0])), rel=1e-6, abs=1e-12)
    assert floors["both"] == pytest.approx(ate(np.array([direction[0], direction[1], 1.0])), rel=1e-6)
    assert floors["both"] < 1e-2 * floors["none"]


def test_vehicle_floors_of_a_turning_drive_with_an_offset():
    """`vehicle_floors`: a drive along a circle is the vehicle model's exactly (every floor 0); a
    camera that also travels 0.01 to the side and 0.005 below its chord is charged for it until
    the offset is modelled: "vertical" takes the vertical part away, "both" all of it."""
    turn = -0.011
    for offset, want in (((0.0, 0.0), ("zero", "zero", "zero")), ((0.01, 0.005), ("some", "some", "zero"))):
        direction = np.array([math.tan(turn / 2) + offset[0], offset[1], 1.0])
        t = 0.9 * direction / np.linalg.norm(direction)
        step = pose_vec_to_mat(torch.tensor([[*t, 0.0, turn, 0.0]], dtype=torch.float64))[0].numpy()
        poses = np.stack([np.linalg.matrix_power(step, k) for k in range(8)])
        floors = vehicle_floors(poses, 3)
        for name, kind in zip(("none", "vertical", "both"), want):
            assert (floors[name] < 1e-6) == (kind == "zero"), (offset, name, floors)  # 0.9 m steps
        if offset[0]:
            assert floors["none"] > floors["vertical"] > 1e-3  # the sideways part is still charged


def test_travel_direction_refuses_a_sequence_that_does_not_move():
    with pytest.raises(ValueError, match="does not move"):
        travel_direction_deg(np.repeat(np.eye(4)[None], 3, axis=0))
    with pytest.raises(ValueError, match=">= 2 poses"):
        travel_direction_deg(np.eye(4)[None])
