"""The rotation-consistency loss: exact turned motions, a crop that hides the turned edges, and
a loss that is zero exactly when the prediction on the turned snippet is consistent."""

import math

import pytest
import torch

from vid2depth.data.augment import rotate_cameras
from vid2depth.geometry.camera import invert_intrinsics
from vid2depth.geometry.pose import euler_to_rotation, pose_vec_to_mat
from vid2depth.losses.rotation import (
    rotation_consistency_loss, turn_margin, turned_motion, turned_snippets,
)

K = torch.tensor([[60.0, 0.0, 51.5], [0.0, 60.0, 15.5], [0.0, 0.0, 1.0]])


def _random_motion(batch: int, pairs: int, generator: torch.Generator) -> torch.Tensor:
    t = torch.randn(batch, pairs, 3, generator=generator, dtype=torch.float64) * 0.3
    r = torch.randn(batch, pairs, 3, generator=generator, dtype=torch.float64) * 0.05
    return torch.cat([t, r], dim=-1)


def test_no_turn_keeps_the_motion():
    g = torch.Generator().manual_seed(0)
    motion = _random_motion(2, 2, g)
    torch.testing.assert_close(turned_motion(motion, torch.zeros(2, 3, 3, dtype=torch.float64)), motion)


def test_turned_motion_maps_points_between_the_turned_cameras():
    """A point seen by turned camera k+1 at X' is at R_{k+1} X' in camera k+1's original frame,
    at T R_{k+1} X' in camera k's, and at R_k^-1 T R_{k+1} X' in turned camera k's."""
    g = torch.Generator().manual_seed(1)
    motion = _random_motion(3, 2, g)
    angles = (torch.rand(3, 3, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.05
    turned = turned_motion(motion, angles)
    points = torch.randn(5, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)
    for b in range(3):
        for k in range(2):
            R_k, R_next = euler_to_rotation(angles[b, k:k + 2])
            T = pose_vec_to_mat(motion[b, k][None])[0]
            in_original_k = (T[:3, :3] @ (R_next @ points.T) + T[:3, 3:]).T
            expected = (R_k.T @ in_original_k.T).T
            T_turned = pose_vec_to_mat(turned[b, k][None])[0]
            got = (T_turned[:3, :3] @ points.T + T_turned[:3, 3:]).T
            torch.testing.assert_close(got, expected)


def test_margin_covers_every_move_of_the_crop():
    """Every pixel left after cropping samples the original inside the image, with room for
    bilinear sampling: the crop never shows a repeated edge."""
    g = torch.Generator().manual_seed(2)
    height, width = 32, 104
    Kb = K.expand(4, 3, 3).double()
    angles = (torch.rand(4, 3, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.03
    m = turn_margin(Kb, angles, height, width)
    assert 1 < m < 12
    ys, xs = torch.meshgrid(torch.arange(m, height - m, dtype=torch.float64),
                            torch.arange(m, width - m, dtype=torch.float64), indexing="ij")
    rays = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1).reshape(-1, 3)
    for b in range(4):
        for n in range(3):
            H = Kb[b] @ euler_to_rotation(angles[b, n][None])[0] @ invert_intrinsics(Kb[b][None])[0]
            source = rays @ H.T
            source = source[:, :2] / source[:, 2:]
            assert source[:, 0].min() >= 0 and source[:, 0].max() <= width - 1
            assert source[:, 1].min() >= 0 and source[:, 1].max() <= height - 1


def test_turned_snippets_are_the_turned_frames_cropped_alike():
    g = torch.Generator().manual_seed(3)
    images = torch.rand(2, 3, 3, 32, 104, generator=g)
    Kb = K.expand(2, 3, 3)
    original, turned, angles = turned_snippets(images, Kb, 0.02, generator=torch.Generator().manual_seed(4))
    assert angles.shape == (2, 3, 3) and angles.abs().max() <= 0.02
    m = (32 - original.shape[-2]) // 2
    assert m == turn_margin(Kb, angles, 32, 104) and original.shape == turned.shape == (2, 9, 32 - 2 * m, 104 - 2 * m)
    torch.testing.assert_close(original, images[..., m:32 - m, m:104 - m].reshape(2, 9, 32 - 2 * m, 104 - 2 * m))
    expected = rotate_cameras(images[1], Kb[1], angles[1])[..., m:32 - m, m:104 - m].reshape(9, 32 - 2 * m, 104 - 2 * m)
    torch.testing.assert_close(turned[1], expected)


def test_an_angle_too_large_for_the_frames_is_refused():
    with pytest.raises(ValueError, match="rotation_consistency_angle=0.3"):
        turned_snippets(torch.rand(1, 3, 3, 32, 104), K.expand(1, 3, 3), 0.3)


def test_loss_is_zero_when_consistent_and_grows_with_a_missed_turn():
    g = torch.Generator().manual_seed(5)
    motion = _random_motion(2, 2, g).float()
    angles = (torch.rand(2, 3, 3, generator=g) * 2 - 1) * 0.01
    consistent = turned_motion(motion, angles)
    assert rotation_consistency_loss(motion, consistent, angles, 0.01) < 1e-4
    # A network blind to the turn predicts the original motion on the turned snippet.
    blind = rotation_consistency_loss(motion, motion, angles, 0.01)
    assert blind > 0.1
    # L1 over the 12 components, in units of the output scale.
    assert math.isclose(float(blind), float((motion - consistent).abs().mean() / 0.01), rel_tol=1e-5)


def test_rotation_only_ignores_the_translation():
    """`model.motion_model=vehicle`'s form: a translation the turned camera's mount cannot give
    costs nothing; a missed turn costs its mean over the rotation components."""
    g = torch.Generator().manual_seed(7)
    motion = _random_motion(2, 2, g).float()
    angles = (torch.rand(2, 3, 3, generator=g) * 2 - 1) * 0.01
    consistent = turned_motion(motion, angles)
    moved = consistent.clone()
    moved[..., :3] += 0.5
    assert rotation_consistency_loss(motion, moved, angles, 0.01, rotation_only=True) < 1e-4
    assert rotation_consistency_loss(motion, moved, angles, 0.01) > 10
    blind = rotation_consistency_loss(motion, motion, angles, 0.01, rotation_only=True)
    want = (motion - consistent)[..., 3:].abs().mean() / 0.01
    assert math.isclose(float(blind), float(want), rel_tol=1e-5)


def test_loss_gradient_reaches_both_predictions():
    g = torch.Generator().manual_seed(6)
    original = _random_motion(1, 2, g).requires_grad_()
    predicted = _random_motion(1, 2, g).requires_grad_()
    angles = (torch.rand(1, 3, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.01
    assert torch.autograd.gradcheck(lambda a, b: rotation_consistency_loss(a, b, angles, 1.0).double(), (original, predicted))


def test_config_refuses_it_with_learned_intrinsics():
    from vid2depth.config import load_config

    metric = ["model.learn_intrinsics=true", "model.focal_relative_motion=false"]
    with pytest.raises(ValueError, match="rotation-consistency loss"):
        load_config(None, [*metric, "loss.rotation_consistency_weight=0.1"])
    with pytest.raises(ValueError, match="rotation_consistency_angle"):
        load_config(None, ["loss.rotation_consistency_weight=0.1", "loss.rotation_consistency_angle=0"])
    # With focal-relative motions (the default with learned intrinsics) the weight is allowed
    # (forward_losses reads the turns' motions with the data's K).
    relative = ["model.learn_intrinsics=true"]
    assert load_config(None, [*relative, "loss.rotation_consistency_weight=0.1"]).loss.rotation_consistency_weight == 0.1
