"""Test-time mount calibration (`vid2depth.eval.mount`) and `evaluate pose --calibrate-mount`."""

import numpy as np
import pytest
import torch

from vid2depth.data.synthetic.dataset import SynthSettings, render_sequence
from vid2depth.eval import mount
from vid2depth.eval.evaluate import MountSetup, evaluate_pose_snippets
from vid2depth.eval.pose import ate_over_snippets, invert_rigid, snippet_starts, true_snippet_motions
from vid2depth.eval.infer import snippet_poses


@pytest.fixture(scope="module")
def drive():
    """A 64x208 drive of 12 frames (81 degrees, ~1 m a frame), its frames as tensors, exact depth
    (the sky, stored as 0, put far away) and exact neighbour motions."""
    sequence = render_sequence(SynthSettings(height=64, width=208), 12, seed=3)
    images = torch.from_numpy(sequence.frames).permute(0, 3, 1, 2).float() / 255
    depth = np.where(sequence.depths > 0, sequence.depths, 1000.0).astype(np.float32)
    starts = list(snippet_starts(len(sequence.frames), 3))
    motions = true_snippet_motions(sequence.poses, 3)  # (S, 2, 4, 4)
    return sequence, images, torch.from_numpy(depth)[:, None], starts, motions


class TestMountRotation:
    def test_hand_computed_directions(self):
        z = np.array([0.0, 0.0, 1.0])
        up = np.radians(5.0)
        np.testing.assert_allclose(mount.mount_rotation(0.0, 5.0) @ z, [0.0, -np.sin(up), np.cos(up)], atol=1e-12)
        right = np.radians(3.0)
        np.testing.assert_allclose(mount.mount_rotation(3.0, 0.0) @ z, [np.sin(right), 0.0, np.cos(right)], atol=1e-12)

    def test_is_a_rotation(self):
        R = mount.mount_rotation(-2.5, 4.0)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)

    def test_apply_mount_turns_and_scales_translations_only(self, drive):
        motions = drive[4]
        R = mount.mount_rotation(1.0, -2.0)
        out = mount.apply_mount(motions, R, scale=2.0)
        np.testing.assert_array_equal(out[..., :3, :3], motions[..., :3, :3])
        np.testing.assert_allclose(out[..., :3, 3], 2.0 * np.einsum("ij,skj->ski", R, motions[..., :3, 3]), atol=1e-12)
        np.testing.assert_array_equal(out[..., 3, :], motions[..., 3, :])
        np.testing.assert_allclose(mount.apply_mount(motions, np.eye(3)), motions)


class TestSnippetPairs:
    def test_each_pair_once_from_its_first_snippet(self):
        motions = np.tile(np.eye(4), (3, 2, 1, 1))
        for i in range(3):
            for k in range(2):
                motions[i, k, 0, 3] = 10 * i + k
        earlier, pairs = mount.snippet_pairs(motions, [0, 1, 2])
        np.testing.assert_array_equal(earlier, [0, 1, 2, 3])
        # Pair 1 is in snippet 0 (k = 1) and snippet 1 (k = 0): the first one's is taken.
        np.testing.assert_array_equal(pairs[:, 0, 3], [0, 1, 11, 21])

    def test_bad_shape(self):
        with pytest.raises(ValueError, match=r"\(S, L - 1, 4, 4\)"):
            mount.snippet_pairs(np.zeros((2, 2, 4, 4)), [0, 1, 2])


class TestPhotometricCost:
    def test_the_true_motion_beats_a_turned_one(self, drive):
        _, images, depth, starts, motions = drive
        earlier, pairs = mount.snippet_pairs(motions, starts)
        K = torch.from_numpy(drive[0].K).float()
        exact = mount.photometric_cost(images, depth, earlier, pairs, K)
        turned = mount.photometric_cost(images, depth, earlier, mount.apply_mount(pairs, mount.mount_rotation(0, 3)), K)
        assert exact < 0.75 * turned  # 0.014 against 0.021: rendering, occlusions and borders stay
        assert mount.photometric_cost(images, depth, earlier, pairs, K, pool=4) < \
            mount.photometric_cost(images, depth, earlier, mount.apply_mount(pairs, mount.mount_rotation(0, 3)), K, pool=4)


    def test_chunks_do_not_change_it(self, drive, monkeypatch):
        _, images, depth, starts, motions = drive
        earlier, pairs = mount.snippet_pairs(motions, starts)
        K = torch.from_numpy(drive[0].K).float()
        whole = mount.photometric_cost(images, depth, earlier, pairs, K, pool=2)
        monkeypatch.setattr(mount, "CHUNK", 3)  # 11 pairs in chunks of 3, 3, 3, 2
        assert mount.photometric_cost(images, depth, earlier, pairs, K, pool=2) == pytest.approx(whole, rel=1e-6)


class TestCalibrateMount:
    @pytest.mark.parametrize(("axes", "error"), [("vertical", (0.0, -3.0)), ("both", (-2.0, -3.0))])
    def test_recovers_a_mount_through_exact_depth(self, drive, axes, error):
        sequence, images, depth, starts, motions = drive
        wrong = mount.apply_mount(motions, mount.mount_rotation(*error))  # travels off the truth
        earlier, pairs = mount.snippet_pairs(wrong, starts)
        found = mount.calibrate_mount(images, depth, earlier, pairs, torch.from_numpy(sequence.K).float(), axes)
        # The found mount undoes the error (an inverse rotation of the same small angles).
        assert found.yaw_deg == pytest.approx(-error[0], abs=0.5)
        assert found.pitch_deg == pytest.approx(-error[1], abs=0.5)
        assert found.scale == pytest.approx(1.0, rel=0.1)
        assert found.cost_after < found.cost_before
        ate = lambda m: ate_over_snippets(sequence.poses, snippet_poses(m))["ate_sfmlearner"]["mean"]  # noqa: E731
        assert ate(mount.apply_mount(wrong, found.rotation())) < 0.3 * ate(wrong)

    def test_bad_inputs(self, drive):
        _, images, depth, starts, motions = drive
        earlier, pairs = mount.snippet_pairs(motions, starts)
        K = torch.eye(3)
        with pytest.raises(ValueError, match="axes"):
            mount.calibrate_mount(images, depth, earlier, pairs, K, axes="sideways")
        with pytest.raises(ValueError, match="frames 1..12, but there are 12 frames"):
            mount.calibrate_mount(images, depth, earlier + 1, pairs, K)
        with pytest.raises(ValueError, match="at least one pair"):
            mount.calibrate_mount(images, depth, earlier[:0], pairs[:0], K)
        bad = pairs.copy()
        bad[0, 0, 3] = np.nan
        with pytest.raises(ValueError, match="non-finite"):
            mount.calibrate_mount(images, depth, earlier, bad, K)
        with pytest.raises(ValueError, match="depths"):
            mount.calibrate_mount(images, depth[:-1], earlier, pairs, K)

    def test_reads_at_most_max_pairs(self, drive, monkeypatch):
        sequence, images, depth, starts, motions = drive
        earlier, pairs = mount.snippet_pairs(motions, starts)
        seen = []
        original = mount.photometric_cost
        monkeypatch.setattr(mount, "photometric_cost", lambda i, d, e, m, K, pool=1: seen.append(len(e)) or original(i, d, e, m, K, pool))
        mount.calibrate_mount(images, depth, earlier, pairs, torch.from_numpy(sequence.K).float(), max_pairs=4)
        assert set(seen) == {4}


def test_evaluate_pose_snippets_with_a_mount_needs_intrinsics_first(drive):
    sequence = drive[0]
    with pytest.raises(ValueError, match="intrinsics K"):
        evaluate_pose_snippets(torch.nn.Identity(), sequence.frames, sequence.poses, 3, 64, 208, "cpu",
                               progress=False, mount=MountSetup(torch.nn.Identity()))
    with pytest.raises(ValueError, match="mount axes"):
        MountSetup(torch.nn.Identity(), "sideways")
