import math

import pytest
import torch

from vid2depth.geometry.pose import (
    compose_poses,
    euler_to_rotation,
    invert_pose,
    mat_to_pose_vec,
    pose_vec_to_mat,
    rotation_to_euler,
    so3_exp,
    so3_log,
)

EYE4 = torch.eye(4, dtype=torch.float64)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float64)


def _random_vecs(batch, scale=0.5):
    torch.manual_seed(0)
    return torch.cat([torch.randn(batch, 3), torch.rand(batch, 3) * 2 - 1], dim=1).double() * scale


def test_rotation_order_is_x_y_z():
    R = euler_to_rotation(torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64))[0]
    torch.testing.assert_close(R, _rx(0.3) @ _ry(-0.2) @ _rz(0.5))


def test_hand_computed_translation():
    T = pose_vec_to_mat(torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]]))
    assert T[0, :3, 3].tolist() == [1.0, 2.0, 3.0]
    torch.testing.assert_close(T[0, :3, :3], torch.eye(3))


@pytest.mark.parametrize("batch", [1, 3])
def test_vec_mat_round_trip(batch):
    vec = _random_vecs(batch)
    torch.testing.assert_close(mat_to_pose_vec(pose_vec_to_mat(vec)), vec)


def test_euler_gimbal_lock_round_trips_the_matrix():
    R = euler_to_rotation(torch.tensor([[0.4, math.pi / 2, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(euler_to_rotation(rotation_to_euler(R)), R)


@pytest.mark.parametrize("batch", [1, 3])
def test_inverse_and_composition(batch):
    T = pose_vec_to_mat(_random_vecs(batch))
    torch.testing.assert_close(compose_poses(T, invert_pose(T)), EYE4.expand(batch, 4, 4))
    torch.testing.assert_close(invert_pose(T), torch.linalg.inv(T))
    T2 = pose_vec_to_mat(_random_vecs(batch, 0.3).flip(0))
    torch.testing.assert_close(invert_pose(compose_poses(T, T2)), compose_poses(invert_pose(T2), invert_pose(T)))


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 2.0, math.pi - 1e-4, math.pi])
def test_exp_log_round_trip(angle):
    axis = torch.tensor([[0.48, -0.6, 0.64]], dtype=torch.float64)
    w = axis * angle
    R = so3_exp(w)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64)[None])
    torch.testing.assert_close(so3_exp(so3_log(R)), R, atol=1e-9, rtol=1e-9)
    if angle < math.pi - 1e-3:
        torch.testing.assert_close(so3_log(R), w, atol=1e-9, rtol=1e-7)


def test_exp_matches_euler_about_x():
    torch.testing.assert_close(so3_exp(torch.tensor([[0.7, 0.0, 0.0]], dtype=torch.float64))[0], _rx(0.7))


def test_exp_gradients_finite_at_zero():
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    so3_exp(w).sum().backward()
    assert torch.isfinite(w.grad).all()
    assert torch.autograd.gradcheck(so3_exp, (torch.randn(2, 3, dtype=torch.float64).requires_grad_(),))


def test_pose_vec_gradcheck():
    vec = _random_vecs(2).requires_grad_()
    assert torch.autograd.gradcheck(pose_vec_to_mat, (vec,))


def test_bad_shapes():
    with pytest.raises(ValueError, match="pose vector"):
        pose_vec_to_mat(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="T_b_c"):
        compose_poses(torch.eye(4).expand(2, 4, 4), torch.eye(4).expand(3, 4, 4))
