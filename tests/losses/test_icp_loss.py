import math

import pytest
import torch

from vid2depth.geometry.camera import backproject, invert_intrinsics, make_intrinsics
from vid2depth.geometry.pose import euler_to_rotation, invert_pose, mat_to_pose_vec
from vid2depth.losses.icp import approximate_icp, icp_loss

pytestmark = pytest.mark.usefixtures("one_thread")

H, W = 60, 88
METRICS = ("point_to_plane", "point_to_point")

# A room seen from inside: a convex polyhedron (x right, y down, z forward), one face cut at a
# slant, as (outward normal, offset) with interior n . x < offset.
_FACES = [
    ((1.0, 0.0, 0.0), 4.0),
    ((-1.0, 0.0, 0.0), 4.0),
    ((0.0, 1.0, 0.0), 1.5),  # floor
    ((0.0, -1.0, 0.0), 2.5),  # ceiling
    ((0.0, 0.0, 1.0), 16.0),  # back wall
    ((0.0, 0.0, -1.0), 5.0),
    ((0.6, 0.0, 0.8), 9.0),  # slanted corner
]


def _K(batch=1):
    return make_intrinsics(72.0, 72.0, (W - 1) / 2, (H - 1) / 2, dtype=torch.float64).expand(batch, 3, 3).clone()


def _pose(vec):
    """`(6,)` -> `(4, 4)` with R = Rx Ry Rz, float64."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = euler_to_rotation(torch.tensor([vec[3:]], dtype=torch.float64))[0]
    T[:3, 3] = torch.tensor(vec[:3], dtype=torch.float64)
    return T


def _render(T_world_cam):
    """Depth `(1, 1, H, W)` of the room for a camera at `T_world_cam`."""
    rays = backproject(torch.ones(1, 1, H, W, dtype=torch.float64), invert_intrinsics(_K()))[0]  # z = 1
    directions = rays @ T_world_cam[:3, :3].T
    origin = T_world_cam[:3, 3]
    depth = torch.full((H, W), math.inf, dtype=torch.float64)
    for normal, offset in _FACES:
        n = torch.tensor(normal, dtype=torch.float64)
        n = n / n.norm()
        along = directions @ n
        hit = (offset - n @ origin) / along
        depth = torch.where((along > 1e-9) & (hit > 0), torch.minimum(depth, hit), depth)
    return depth[None, None]


def _scene():
    """Frame i's cloud, frame j's true depth and the true ego-motion vector of T_i_j."""
    T_world_i = _pose([0.3, 0.1, 0.0, 0.08, 0.35, 0.02])  # turned, so no face is axis-aligned
    T_i_j = _pose([0.05, 0.02, 0.3, 0.01, -0.02, 0.015])
    depth_i = _render(T_world_i)
    depth_j = _render(T_world_i @ T_i_j)
    Q = backproject(depth_i, invert_intrinsics(_K()))
    return Q, depth_j, mat_to_pose_vec(T_i_j[None])


def _smooth_noise(amplitude):
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    return (1 + amplitude * torch.sin(u / 3 + 1) * torch.cos(v / 4))[None, None]


@pytest.mark.parametrize("metric", METRICS)
def test_one_step_along_the_approximate_gradient_reduces_both_errors(metric):
    Q, depth_true, ego_true = _scene()
    delta = torch.tensor([[0.03, -0.025, 0.04, 0.012, -0.01, 0.015]], dtype=torch.float64)
    ego = (ego_true + delta).requires_grad_(True)
    depth = (depth_true * _smooth_noise(0.04)).requires_grad_(True)
    P = backproject(depth, invert_intrinsics(_K()))
    correspondence = "projective" if metric == "point_to_plane" else "nearest"
    transform_loss, residual_loss = icp_loss(P, ego, Q, _K(), metric, correspondence, iterations=20)
    (transform_loss + residual_loss).backward()
    assert ego.grad is not None and depth.grad is not None and depth.grad.abs().sum() > 0
    with torch.no_grad():
        # Sign gradients: steps of 1/5 of the smallest ego-motion error and ~1 cm of depth.
        ego_step = ego - 0.002 * 6 * ego.grad
        depth_step = depth - 0.01 * 3 * H * W * depth.grad
        assert (ego_step - ego_true).abs().sum() < (ego - ego_true).abs().sum()
        assert (depth_step - depth_true).abs().mean() < (depth - depth_true).abs().mean()
        # And the step moves every ego-motion component toward the truth.
        assert ((ego_step - ego_true).abs() < (ego - ego_true).abs()).all()


@pytest.mark.parametrize("metric", METRICS)
def test_depth_error_alone_is_reduced(metric):
    Q, depth_true, ego_true = _scene()
    depth = (depth_true * _smooth_noise(0.05)).requires_grad_(True)
    P = backproject(depth, invert_intrinsics(_K()))
    _, residual_loss = icp_loss(P, ego_true, Q, _K(), metric, iterations=20)
    residual_loss.backward()
    with torch.no_grad():
        stepped = depth - 0.01 * 3 * H * W * depth.grad
        before = (depth - depth_true).abs()
        after = (stepped - depth_true).abs()
        assert after.mean() < before.mean()
        moved = depth.grad != 0
        assert moved.float().mean() > 0.5
        assert (after < before)[moved].float().mean() > 0.8


def test_backward_is_minus_the_output_gradients_and_nothing_to_q():
    Q, depth_true, ego_true = _scene()
    Q = Q.clone().requires_grad_(True)
    K = _K().requires_grad_(True)
    P = backproject(depth_true * _smooth_noise(0.03), invert_intrinsics(_K())).requires_grad_(True)
    ego = (ego_true + 0.01).requires_grad_(True)
    transform, residual = approximate_icp(P, ego, Q, K)
    weights_t, weights_r = torch.randn_like(transform), torch.randn_like(residual)
    ((transform * weights_t).sum() + (residual * weights_r).sum()).backward()
    assert torch.equal(ego.grad, -weights_t)
    assert torch.equal(P.grad, -weights_r)
    assert Q.grad is None and K.grad is None


def test_loss_reductions_and_alignment():
    Q, depth_true, ego_true = _scene()
    P = backproject(depth_true, invert_intrinsics(_K()))
    ego = ego_true + 0.02
    transform, residual = approximate_icp(P, ego, Q, _K())
    transform_loss, residual_loss = icp_loss(P, ego, Q, _K())
    torch.testing.assert_close(transform_loss, transform.abs().mean())
    torch.testing.assert_close(residual_loss, residual.abs().mean())
    assert transform_loss > 1e-3
    # The true ego-motion on the true depth leaves (almost) nothing to correct: what remains is
    # the bias of resampling the room at 60x88 (blended normals at its edges).
    aligned_t, aligned_r = icp_loss(P, ego_true, Q, _K(), iterations=20)
    assert aligned_t < 0.1 * transform_loss
    noisy = backproject(depth_true * _smooth_noise(0.05), invert_intrinsics(_K()))
    assert icp_loss(noisy, ego_true, Q, _K(), iterations=20)[1] > 5 * aligned_r


def test_dtypes_and_autocast():
    Q, depth_true, ego_true = _scene()
    P = backproject(depth_true, invert_intrinsics(_K())).float().requires_grad_(True)
    ego = (ego_true + 0.01).float().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        transform_loss, residual_loss = icp_loss(P, ego, Q.float(), _K().float())
    assert transform_loss.dtype == torch.float32 and torch.isfinite(transform_loss)
    (transform_loss + residual_loss).backward()
    assert P.grad.dtype == torch.float32 and ego.grad.dtype == torch.float32
    reference = icp_loss(P.detach(), ego.detach(), Q.float(), _K().float())
    torch.testing.assert_close(transform_loss, reference[0])


def test_bad_shapes():
    Q, depth_true, ego_true = _scene()
    P = backproject(depth_true, invert_intrinsics(_K()))
    with pytest.raises(ValueError, match="egomotion_vec"):
        icp_loss(P, ego_true[:, :5], Q, _K())
    with pytest.raises(ValueError, match="points_src"):
        icp_loss(P, ego_true, Q[:, 1:], _K())
    with pytest.raises(ValueError, match="metric"):
        icp_loss(P, ego_true, Q, _K(), metric="plane")


def test_frame_direction_matches_the_warp_convention():
    # P is frame j's cloud and T_i_j maps it into frame i; the reverse pair takes frame i's
    # cloud with the exact inverse. Both are aligned at the truth, the wrong direction is not.
    Q, depth_j, ego_true = _scene()
    P = backproject(depth_j, invert_intrinsics(_K()))
    T_j_i = invert_pose(_pose(ego_true[0].tolist())[None])
    reverse, _ = icp_loss(Q, mat_to_pose_vec(T_j_i), P, _K(), iterations=20)
    wrong, _ = icp_loss(Q, ego_true, P, _K(), iterations=20)
    assert reverse < 2e-3 and wrong > 10 * reverse


def test_training_objective_with_the_real_3d_loss():
    # compute_losses with the 3D loss on: every scale and ordered pair runs the real ICP, and
    # the gradient reaches every disparity map and the ego-motion, finite.
    from vid2depth.config import LossConfig
    from vid2depth.losses.total import compute_losses

    generator = torch.Generator().manual_seed(0)
    B, N, h, w = 2, 3, 32, 64
    images = [torch.rand(B, 3, h, w, generator=generator) for _ in range(N)]
    disps = [
        [(0.2 + 0.05 * torch.rand(B, 1, h >> s, w >> s, generator=generator)).requires_grad_(True) for s in range(4)]
        for _ in range(N)
    ]
    egomotion = (0.01 * torch.randn(B, N - 1, 6, generator=generator)).requires_grad_(True)
    K = torch.tensor([[0.58 * w, 0, (w - 1) / 2], [0, 1.92 * h, (h - 1) / 2], [0, 0, 1.0]]).expand(B, 3, 3)
    loss, terms, _ = compute_losses(images, disps, egomotion, K, LossConfig(icp_weight=0.1))
    assert torch.isfinite(loss) and terms["icp"] > 0
    torch.testing.assert_close(terms["icp"], terms["icp_transform"] + terms["icp_residual"])
    grads = torch.autograd.grad(loss, [egomotion, *(d for frame in disps for d in frame)])
    assert all(torch.isfinite(g).all() and (g != 0).any() for g in grads)


def test_points_outside_valid_tgt_take_no_part():
    # A block of frame j moved on its own (20% nearer than the rigid scene would put it): left
    # out through valid_tgt, its points get zero residual and zero gradient, and ICP, no longer
    # pulled by them, finds the true ego-motion again.
    Q, depth_true, ego_true = _scene()
    depth = depth_true.clone()
    depth[..., 20:40, 30:60] *= 0.8
    valid = torch.ones(1, H, W, dtype=torch.bool)
    valid[:, 20:40, 30:60] = False
    P = backproject(depth, invert_intrinsics(_K())).requires_grad_(True)
    transform, residual = approximate_icp(P, ego_true, Q, _K(), iterations=20, valid_tgt=valid)
    (transform.abs().mean() + residual.abs().mean()).backward()
    assert (residual[~valid] == 0).all() and (residual[valid] != 0).any()
    assert (P.grad[~valid] == 0).all() and (P.grad[valid] != 0).any()
    unmasked, _ = approximate_icp(P, ego_true, Q, _K(), iterations=20)
    assert transform.abs().sum() < 0.2 * unmasked.abs().sum()
    with pytest.raises(ValueError, match="valid_tgt"):
        approximate_icp(P, ego_true, Q, _K(), valid_tgt=valid[:, :-1])
