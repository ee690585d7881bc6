import math

import pytest
import torch

from vid2depth.config import UNKNOWN_CAMERA_HFOV_DEG
from vid2depth.geometry.camera import intrinsics_from_hfov
from vid2depth.models.pose_net import INTRINSICS_OUTPUT_SCALE, OUTPUT_SCALE, PRINCIPAL_POINT_RANGE, PoseNet

WIDTH = 0.25


@pytest.mark.parametrize("num_frames", [2, 3, 5])
@pytest.mark.parametrize("batch", [1, 4])
def test_output_shape(num_frames, batch):
    net = PoseNet(num_frames=num_frames, width=WIDTH).eval()
    with torch.no_grad():
        motion = net(torch.rand(batch, 3 * num_frames, 32, 96))
    assert motion.shape == (batch, num_frames - 1, 6)


@pytest.mark.parametrize("height, width", [(128, 416), (30, 90), (1, 1)])
def test_any_image_size(height, width):
    assert PoseNet(3, WIDTH)(torch.rand(2, 9, height, width)).shape == (2, 2, 6)


def test_output_is_the_scaled_spatial_mean_of_the_prediction():
    torch.manual_seed(0)
    net = PoseNet(3, WIDTH).eval()
    stack = torch.rand(2, 9, 64, 64)
    with torch.no_grad():
        pred = net.pred(net.convs(stack * 2 - 1))  # (2, 12, 1, 1)
        expected = OUTPUT_SCALE * pred.mean(dim=(2, 3)).view(2, 2, 6)
        torch.testing.assert_close(net(stack), expected)


def test_initial_motion_is_near_identity():
    torch.manual_seed(0)
    motion = PoseNet(3)(torch.rand(2, 9, 64, 208))
    assert motion.abs().max() < 0.1


def test_prediction_channels_map_to_pairs_then_components():
    # Channel 6 k + c of the prediction is component c of vector k.
    torch.manual_seed(0)
    net = PoseNet(3, WIDTH).eval()
    with torch.no_grad():
        net.pred.weight.zero_()
        net.pred.bias.copy_(torch.arange(12.0))
        motion = net(torch.rand(1, 9, 32, 32))
    torch.testing.assert_close(motion, OUTPUT_SCALE * torch.arange(12.0).view(1, 2, 6))


def test_paper_widths_by_default():
    net = PoseNet()
    convs = [block[0] for block in net.convs]
    assert [c.out_channels for c in convs] == [16, 32, 64, 128, 256, 256, 256]
    assert [c.kernel_size[0] for c in convs] == [7, 5, 3, 3, 3, 3, 3]
    assert all(c.stride == (2, 2) for c in convs)
    assert convs[0].in_channels == 9
    assert net.pred.out_channels == 12 and net.pred.kernel_size == (1, 1)


def test_batch_norm_eval_mode_is_per_sample():
    torch.manual_seed(1)
    net = PoseNet(3, WIDTH)
    net(torch.rand(4, 9, 32, 32))
    net.eval()
    a, b = torch.rand(1, 9, 32, 32), torch.rand(1, 9, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(net(a), net(torch.cat([a, b]))[:1])


def test_gradients_reach_every_parameter():
    net = PoseNet(3, WIDTH)
    net(torch.rand(2, 9, 64, 64)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_bad_inputs_raise():
    net = PoseNet(3, WIDTH)
    with pytest.raises(ValueError, match="frame stack"):
        net(torch.rand(1, 6, 32, 32))
    with pytest.raises(ValueError, match="frame stack"):
        net(torch.rand(9, 32, 32))
    with pytest.raises(ValueError, match="num_frames"):
        PoseNet(num_frames=1)


@pytest.mark.parametrize("norm, layer", [("batch", torch.nn.BatchNorm2d), ("none", torch.nn.Identity)])
def test_norm_choices(norm, layer):
    net = PoseNet(3, WIDTH, norm=norm)
    blocks = list(net.convs)
    assert all(isinstance(block[1], layer) for block in blocks)
    # A conv has a bias exactly when no normaliser follows it.
    assert all((block[0].bias is not None) == (norm == "none") for block in blocks)
    with pytest.raises(ValueError, match="norm must be one of"):
        PoseNet(3, WIDTH, norm="group")


def test_without_batch_norm_training_and_eval_mode_agree():
    # No batch statistics: what a batch of 4 sees in training is what one stack sees at test time.
    torch.manual_seed(2)
    net = PoseNet(3, WIDTH, norm="none")
    stacks = torch.rand(4, 9, 32, 32)
    with torch.no_grad():
        trained = net.train()(stacks)
        torch.testing.assert_close(net.eval()(stacks[:1]), trained[:1])


# The intrinsics head (model.learn_intrinsics).


@pytest.mark.parametrize("height, width", [(64, 208), (128, 416), (48, 48)])
def test_fresh_intrinsics_head_starts_at_the_nominal_camera(height, width):
    net = PoseNet(3, WIDTH, learn_intrinsics=True)
    motion, K = net(torch.rand(2, 9, height, width), with_intrinsics=True)
    assert motion.shape == (2, 2, 6) and K.shape == (2, 3, 3)
    # 60 degrees horizontally, square pixels, the principal point at the centre, for every aspect.
    expected = intrinsics_from_hfov(width, height, UNKNOWN_CAMERA_HFOV_DEG)
    torch.testing.assert_close(K, expected.expand(2, 3, 3))


def test_intrinsics_head_leaves_the_motion_and_the_initialisation_alone():
    torch.manual_seed(0)
    plain = PoseNet(3, WIDTH).eval()
    torch.manual_seed(0)
    learning = PoseNet(3, WIDTH, learn_intrinsics=True).eval()
    assert not any(name.startswith("intrinsics") for name in plain.state_dict())
    shared = plain.state_dict()
    for name, value in learning.state_dict().items():
        if not name.startswith("intrinsics."):
            assert torch.equal(value, shared[name]), name
    stack = torch.rand(2, 9, 32, 96)
    with torch.no_grad():
        assert torch.equal(learning(stack), plain(stack))
        assert torch.equal(learning(stack, with_intrinsics=True)[0], plain(stack))


def test_intrinsics_head_mapping_by_hand():
    # Zero weights and a bias chosen by hand: softplus(z0) = 1, z1 = 0, tanh(z2) = 0.5, tanh(z3) = -0.25.
    net = PoseNet(3, WIDTH, learn_intrinsics=True).eval()
    head = net.intrinsics
    z = torch.tensor([math.log(math.e - 1), 0.0, math.atanh(0.5), -math.atanh(0.25)])  # softplus(z0) = 1
    with torch.no_grad():
        head.linear.bias.copy_(z / INTRINSICS_OUTPUT_SCALE)
    K = head(torch.rand(1, head.linear.in_features, 2, 3), 40, 100)[0]
    f0 = 50.0 / math.tan(math.radians(UNKNOWN_CAMERA_HFOV_DEG / 2))
    assert float(K[0, 0]) == pytest.approx(f0 / math.log(2), rel=1e-5)
    assert float(K[1, 1]) == pytest.approx(f0, rel=1e-5)
    assert float(K[0, 2]) == pytest.approx(49.5 + PRINCIPAL_POINT_RANGE * 100 * 0.5, rel=1e-5)
    assert float(K[1, 2]) == pytest.approx(19.5 - PRINCIPAL_POINT_RANGE * 40 * 0.25, rel=1e-5)
    assert K[2].tolist() == [0.0, 0.0, 1.0] and float(K[0, 1]) == 0.0


def test_intrinsics_are_float32_under_bfloat16_autocast_and_get_gradients():
    net = PoseNet(3, WIDTH, learn_intrinsics=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, K = net(torch.rand(2, 9, 32, 96), with_intrinsics=True)
    assert K.dtype == torch.float32
    K[:, 0, 0].sum().backward()
    assert net.intrinsics.linear.bias.grad[0] > 0 and net.intrinsics.linear.weight.grad[0].abs().sum() > 0


def test_intrinsics_asked_of_a_net_without_the_head():
    with pytest.raises(ValueError, match="without learn_intrinsics"):
        PoseNet(3, WIDTH)(torch.rand(1, 9, 32, 96), with_intrinsics=True)


@pytest.mark.parametrize("with_intrinsics", [False, True])
def test_extra_stacks_get_the_motions_a_separate_call_gives(with_intrinsics):
    """The rotation-consistency loss's stacks (another size) ride along in the same call."""
    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, learn_intrinsics=with_intrinsics).eval()
    stack, extra = torch.rand(2, 9, 32, 96), torch.rand(4, 9, 24, 80)
    with torch.no_grad():
        outputs = net(stack, with_intrinsics=with_intrinsics, extra=extra)
        assert len(outputs) == (3 if with_intrinsics else 2)
        torch.testing.assert_close(outputs[0], net(stack))
        torch.testing.assert_close(outputs[-1], net(extra))
        if with_intrinsics:
            torch.testing.assert_close(outputs[1], net(stack, with_intrinsics=True)[1])


def test_pose_inputs_of_the_config_are_the_networks():
    from vid2depth.config import POSE_INPUTS
    from vid2depth.models.pose_net import MOTION_FEATURES

    assert POSE_INPUTS == MOTION_FEATURES


@pytest.mark.parametrize("shift", [0.5, -1.0, 2.0])
def test_normal_flow_of_a_shifted_ramp_is_the_shift(shift):
    """Grey level 0.05 x (a ramp along x) moved right by `shift` pixels: It = -0.05 shift and
    Ix = 0.05 everywhere, so u = shift Ix^2 / (Ix^2 + eps) and v = 0, at every blur."""
    from vid2depth.models.pose_net import NORMAL_FLOW_EPS, normal_flow

    x = torch.arange(20, dtype=torch.float64)
    first = (0.05 * x + 0.02).expand(1, 3, 8, 20)
    second = (0.05 * (x - shift) + 0.1).expand(1, 3, 8, 20)  # a brighter start: It includes it
    second = second - 0.08  # ... and take it back, so the images differ by the shift alone
    expected_u = shift * 0.05**2 / (0.05**2 + NORMAL_FLOW_EPS)
    for blur in (1, 3):
        flow = normal_flow(first, second, blur)
        assert flow.shape == (1, 2, 8, 20)
        # Blurring a ramp with count_include_pad=False shifts it at the borders: look inside.
        inner = flow[..., blur:-blur] if blur > 1 else flow
        torch.testing.assert_close(inner[:, 0], torch.full_like(inner[:, 0], expected_u))
        torch.testing.assert_close(inner[:, 1], torch.zeros_like(inner[:, 1]))


def test_derivative_is_torch_gradients():
    from vid2depth.models.pose_net import _derivative

    image = torch.rand(2, 1, 5, 7, dtype=torch.float64)
    for dim in (2, 3):
        torch.testing.assert_close(_derivative(image, dim), torch.gradient(image, dim=dim)[0], rtol=0, atol=1e-15)


def test_normal_flow_is_zero_for_still_frames_and_clipped_where_flat():
    from vid2depth.models.pose_net import NORMAL_FLOW_LIMIT, normal_flow

    image = torch.rand(2, 3, 16, 24, generator=torch.Generator().manual_seed(0))
    assert normal_flow(image, image, 1).abs().max() == 0
    flat_then_brighter = normal_flow(torch.full((1, 3, 4, 4), 0.5), torch.full((1, 3, 4, 4), 0.9), 1)
    assert flat_then_brighter.abs().max() <= NORMAL_FLOW_LIMIT


def test_solve_spd_is_a_linear_solve():
    from vid2depth.models.pose_net import _solve_spd

    g = torch.Generator().manual_seed(0)
    M = torch.randn(5, 6, 6, dtype=torch.float64, generator=g)
    A = M @ M.transpose(1, 2) + 0.01 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(5, 6, dtype=torch.float64, generator=g)
    torch.testing.assert_close(_solve_spd(A, b), torch.linalg.solve(A, b), rtol=1e-9, atol=1e-9)


def _texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A smooth grey pattern in [0.2, 0.8] at positions x, y (pixels), as an RGB image."""
    grey = 0.5 + 0.1 * torch.sin(0.31 * x + 0.17 * y) + 0.1 * torch.cos(0.23 * x - 0.41 * y + 1.0) + 0.1 * torch.sin(0.13 * y)
    return grey.expand(1, 3, *grey.shape)


@pytest.mark.parametrize("shift", [(0.3, 0.0), (-0.8, 0.4)])
def test_affine_flow_of_a_shifted_pattern_is_the_shift(shift):
    """The pattern moved by (sx, sy) pixels: second(x, y) = first(x - sx, y - sy), so the flow is
    the constant (sx, sy): a0 = sx, b0 = sy and no change over the image, to within the
    linearisation's error (second order in the shift)."""
    from vid2depth.models.pose_net import affine_flow

    ys, xs = torch.meshgrid(torch.arange(40, dtype=torch.float64), torch.arange(120, dtype=torch.float64), indexing="ij")
    first, second = _texture(xs, ys), _texture(xs - shift[0], ys - shift[1])
    for blur in (1, 3, 7):
        a0, a1, a2, b0, b1, b2 = affine_flow(first, second, blur)[0].tolist()
        assert (a0, b0) == pytest.approx(shift, rel=0.07, abs=0.02)
        assert max(abs(a1), abs(a2), abs(b1), abs(b2)) < 0.04


def test_affine_flow_of_a_pooled_level_is_in_pixels_of_the_input():
    """A shift of (6, -2) pixels measured on the image averaged over 4 x 4 pixels, where it is
    (1.5, -0.5) of that image's pixels, and given back in the input's pixels."""
    from vid2depth.models.pose_net import affine_flow

    ys, xs = torch.meshgrid(torch.arange(80, dtype=torch.float64), torch.arange(240, dtype=torch.float64), indexing="ij")
    first, second = _texture(xs / 4, ys / 4), _texture((xs - 6.0) / 4, (ys + 2.0) / 4)
    a0, a1, a2, b0, b1, b2 = affine_flow(first, second, 1, pool=4)[0].tolist()
    assert (a0, b0) == pytest.approx((6.0, -2.0), rel=0.1)
    assert max(abs(a1), abs(a2), abs(b1), abs(b2)) < 0.3


def test_affine_flow_of_a_zoom_is_its_divergence():
    """Zoomed by 1 + e about the image centre: the flow is e times each pixel's offset from the
    centre, so a1 = b2 = e * (half the width), and the rest ~0."""
    from vid2depth.models.pose_net import affine_flow

    height, width, e = 40, 120, 0.01
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    cx, cy = (width - 1) / 2, (height - 1) / 2
    first = _texture(xs, ys)
    second = _texture(cx + (xs - cx) / (1 + e), cy + (ys - cy) / (1 + e))
    a0, a1, a2, b0, b1, b2 = affine_flow(first, second, 1)[0].tolist()
    assert a1 == pytest.approx(e * width / 2, rel=0.05) and b2 == pytest.approx(e * width / 2, rel=0.05)
    assert max(abs(a0), abs(a2), abs(b0), abs(b1)) < 0.02


@pytest.mark.parametrize("shift", [(6.5, -3.2), (-11.0, 1.5)])
def test_refined_affine_flow_measures_a_shift_of_many_pixels(shift):
    """A hand-held turn moves the image by many pixels: one linearised fit at full resolution
    misses it, the coarse-to-fine fit measures it to a fraction of a pixel. The pattern is
    coarse, as the world's textures are at 64x208 (a fine one aliases at the coarse steps)."""
    from vid2depth.models.pose_net import affine_flow, refined_affine_flow

    ys, xs = torch.meshgrid(torch.arange(64, dtype=torch.float64), torch.arange(208, dtype=torch.float64), indexing="ij")
    first, second = _texture(xs / 2, ys / 2), _texture((xs - shift[0]) / 2, (ys - shift[1]) / 2)
    a0, a1, a2, b0, b1, b2 = refined_affine_flow(first, second)[0].tolist()
    assert (a0, b0) == pytest.approx(shift, abs=0.02)
    assert max(abs(a1), abs(a2), abs(b1), abs(b2)) < 0.02
    for pool, blur in ((1, 1), (4, 3)):  # one linearised fit: 0.8 to 4 pixels off
        one = affine_flow(first, second, blur, pool)[0]
        assert abs(float(one[0]) - shift[0]) > 0.5


def test_warp_affine_by_the_identity_returns_the_image_and_composition_matches_two_warps():
    from vid2depth.models.pose_net import compose_affine, warp_affine

    ys, xs = torch.meshgrid(torch.arange(24, dtype=torch.float64), torch.arange(72, dtype=torch.float64), indexing="ij")
    image = _texture(xs / 2, ys / 2)
    same, valid = warp_affine(image, torch.zeros(1, 6, dtype=torch.float64))
    torch.testing.assert_close(same, image)
    assert bool(valid.all())
    # An integer shift samples exactly the neighbouring pixels; those beyond the image are invalid.
    shifted, valid = warp_affine(image, torch.tensor([[2.0, 0, 0, -1.0, 0, 0]], dtype=torch.float64))
    torch.testing.assert_close(shifted[..., 1:-1, 4:-4], image[..., :-2, 6:-2])
    assert valid[0, 0, 0].sum() == 0 and valid[0, 0, 1:, :-2].all() and valid[0, 0, :, -2:].sum() == 0
    # Warping by u, then the result by d, samples the image where the composed flow says.
    u = torch.tensor([[1.5, 0.8, -0.3, -0.7, 0.2, 0.5]], dtype=torch.float64)
    d = torch.tensor([[-0.4, 0.3, 0.6, 0.9, -0.5, 0.1]], dtype=torch.float64)
    composed = compose_affine(u, d, 72)
    torch.testing.assert_close(compose_affine(u, torch.zeros_like(u), 72), u)
    torch.testing.assert_close(compose_affine(torch.zeros_like(d), d, 72), d)
    twice = warp_affine(warp_affine(image, u)[0], d)[0]
    torch.testing.assert_close(twice[..., 4:-4, 8:-8], warp_affine(image, composed)[0][..., 4:-4, 8:-8], atol=2e-3, rtol=0)


def test_affine_flow_of_still_or_flat_frames_is_zero():
    from vid2depth.models.pose_net import affine_flow

    image = torch.rand(2, 3, 16, 24, generator=torch.Generator().manual_seed(0))
    assert affine_flow(image, image, 1).abs().max() == 0
    assert affine_flow(torch.full((1, 3, 8, 8), 0.5), torch.full((1, 3, 8, 8), 0.9), 1).abs().max() == 0


def test_affine_path_starts_at_zero_and_adds_its_linear_map():
    """A fresh "affine_flow" network predicts what its convs alone predict; its linear layer then
    adds `AFFINE_OUTPUT_SCALE` times its map of the pixel flows to the rotations only."""
    from vid2depth.models.pose_net import AFFINE_LEVELS, AFFINE_OUTPUT_SCALE, OUTPUT_SCALE

    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, motion_features="affine_flow").eval()
    stack = torch.rand(2, 9, 32, 96)
    with torch.no_grad():
        convs_alone = OUTPUT_SCALE * net.pred(net._features(stack)).mean(dim=(2, 3)).view(2, 2, 6)
        torch.testing.assert_close(net(stack), convs_alone)
        assert net.affine_pred.out_features == 3 * 2  # rotations only
        net.affine_pred.weight[1, 0] = 1.0  # pair 0's ry from pair 0's a0 at the first blur
        flows = net._affine_flows(stack)
        assert flows.shape == (2, 6 * len(AFFINE_LEVELS) * 2)
        expected = convs_alone.clone()
        expected[:, 0, 4] += AFFINE_OUTPUT_SCALE * flows[:, 0]
        torch.testing.assert_close(net(stack), expected)


def test_affine_flows_are_every_pair_at_every_level_in_order():
    """The pairs go through the fit together along the batch; the layout is pair-major, then
    level, then the six parameters, each clipped to the level's range."""
    from vid2depth.models.pose_net import AFFINE_LEVELS, NORMAL_FLOW_LIMIT, affine_flow

    net = PoseNet(3, WIDTH, motion_features="affine_flow")
    g = torch.Generator().manual_seed(2)
    stack = torch.rand(3, 9, 32, 96, generator=g)
    stack[:, 3:6] = stack[:, :3].roll(2, dims=3)  # pair 0 a clear shift, pair 1 noise
    frames = stack.split(3, dim=1)
    want = torch.cat([
        affine_flow(frames[k], frames[k + 1], blur, pool).clamp(-NORMAL_FLOW_LIMIT * pool, NORMAL_FLOW_LIMIT * pool)
        for k in range(2) for pool, blur in AFFINE_LEVELS
    ], dim=1)
    torch.testing.assert_close(net._affine_flows(stack), want)


@pytest.mark.parametrize("pose_input", ["affine_flow", "refined_affine_flow"])
def test_motion_inputs_keep_the_output_and_train(pose_input):
    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, motion_features=pose_input)
    stack = torch.rand(2, 9, 32, 96, requires_grad=True)
    motion = net(stack)
    assert motion.shape == (2, 2, 6)
    motion.sum().backward()
    assert all(p.grad is not None for p in net.parameters())
    with pytest.raises(ValueError, match="motion_features"):
        PoseNet(3, WIDTH, motion_features="normal_flow")


def test_motion_models_of_the_config_are_the_networks():
    from vid2depth.config import MOTION_MODELS as CONFIG_MODELS
    from vid2depth.models.pose_net import MOTION_MODELS

    assert CONFIG_MODELS == MOTION_MODELS


def _vehicle_on_a_circle(heading: float, radius: float) -> torch.Tensor:
    """Body-to-world pose of a vehicle driving forward along a circle through the origin, starting
    along +z, after turning by `heading` radians: to the right (towards +x, the circle's centre at
    x = `radius` > 0) for a positive heading and `radius`, to the left for both negative."""
    from vid2depth.geometry.pose import euler_to_rotation

    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = euler_to_rotation(torch.tensor([[0.0, heading, 0.0]], dtype=torch.float64))[0]
    T[:3, 3] = torch.tensor([radius * (1 - math.cos(heading)), 0.0, radius * math.sin(heading)])
    return T


@pytest.mark.parametrize("radius, turn", [(30.0, 0.04), (-12.0, -0.09), (1e6, 1e-6)])
def test_vehicle_motion_is_the_exact_motion_of_a_camera_on_a_vehicle_driving_an_arc(radius, turn):
    """A camera at a vehicle's centre of rotation, looking where it drives along a circle: its
    motion `T_0_1` between two poses, from the rotation alone plus the chord length (the sideways
    outputs are not used)."""
    from vid2depth.geometry.pose import mat_to_pose_vec
    from vid2depth.models.pose_net import vehicle_motion

    start, end = _vehicle_on_a_circle(0.0, radius), _vehicle_on_a_circle(turn, radius)
    want = mat_to_pose_vec((torch.linalg.inv(start) @ end)[None])[0]
    raw = want.clone()
    raw[0], raw[1], raw[2] = 5.0, -3.0, (end[:3, 3] - start[:3, 3]).norm()
    got = vehicle_motion(raw[None, None])[0, 0]
    torch.testing.assert_close(got, want, atol=1e-7, rtol=0)  # asin in mat_to_pose_vec: ~1e-9


def test_vehicle_motion_of_a_camera_ahead_of_the_centre_misses_the_lever_arm():
    """What the model leaves out, pinned: a camera 1.6 m ahead of the rear axle also swings
    sideways by 1.6 m times the turn, which the chord alone does not give."""
    from vid2depth.geometry.pose import mat_to_pose_vec
    from vid2depth.models.pose_net import vehicle_motion

    mount = torch.eye(4, dtype=torch.float64)
    mount[2, 3] = 1.6
    turn = 0.04
    start, end = _vehicle_on_a_circle(0.0, 30.0), _vehicle_on_a_circle(turn, 30.0)
    want = mat_to_pose_vec((torch.linalg.inv(start @ mount) @ (end @ mount))[None])[0]
    raw = want.clone()
    raw[2] = (end[:3, 3] - start[:3, 3]).norm()
    got = vehicle_motion(raw[None])[0]
    assert float(want[0] - got[0]) == pytest.approx(1.6 * math.sin(turn), rel=1e-3)


def test_vehicle_pose_net_keeps_the_networks_rotation_and_drives_along_its_axis():
    from vid2depth.models.pose_net import vehicle_motion

    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, motion_model="vehicle")
    free = PoseNet(3, WIDTH)
    free.load_state_dict(net.state_dict())  # the same weights and keys
    stack = torch.rand(2, 9, 32, 96)
    motion, raw = net(stack), free(stack)
    torch.testing.assert_close(motion[..., 3:], raw[..., 3:])
    torch.testing.assert_close(motion, vehicle_motion(raw))
    # Without a turn the camera moves along its axis by tz.
    straight = raw.clone()
    straight[..., 3:] = 0.0
    moved = vehicle_motion(straight)
    torch.testing.assert_close(moved[..., :2], torch.zeros_like(moved[..., :2]))
    torch.testing.assert_close(moved[..., 2], raw[..., 2])
    with pytest.raises(ValueError, match="motion_model"):
        PoseNet(3, WIDTH, motion_model="car")


@pytest.mark.parametrize("num_frames", [3, 5])
def test_constant_speed_moves_every_pair_of_a_stack_the_mean_distance(num_frames):
    """`constant_speed`: each pair keeps its own rotation, and every pair's chord is the mean of
    the network's per-pair distances; its gradient reaches every pair's distance output."""
    torch.manual_seed(0)
    per_pair = PoseNet(num_frames, WIDTH, motion_model="vehicle").eval()
    shared = PoseNet(num_frames, WIDTH, motion_model="vehicle", constant_speed=True).eval()
    shared.load_state_dict(per_pair.state_dict())  # the same weights and keys
    with torch.no_grad():
        per_pair.pred.bias[2::6] += torch.linspace(0.5, 2.0, num_frames - 1)  # distances that differ by pair
        shared.pred.bias.copy_(per_pair.pred.bias)
    stack = torch.rand(2, 3 * num_frames, 32, 96)
    want, got = per_pair(stack), shared(stack)
    torch.testing.assert_close(got[..., 3:], want[..., 3:])
    distances, mean = want[..., :3].norm(dim=-1), got[..., :3].norm(dim=-1)
    assert float((distances.max(dim=1).values - distances.min(dim=1).values).min()) > 0.005
    torch.testing.assert_close(mean, distances.mean(dim=1, keepdim=True).expand_as(mean))
    got[:, 0, :3].norm(dim=-1).sum().backward()  # the first pair's distance only
    assert all(float(shared.pred.bias.grad[2 + 6 * k].abs()) > 0 for k in range(num_frames - 1))
    with pytest.raises(ValueError, match="constant_speed"):
        PoseNet(num_frames, WIDTH, constant_speed=True)


def test_travel_offsets_of_the_config_are_the_networks():
    from vid2depth.config import TRAVEL_OFFSETS as CONFIG_OFFSETS
    from vid2depth.models.pose_net import TRAVEL_OFFSETS

    assert CONFIG_OFFSETS == TRAVEL_OFFSETS


@pytest.mark.parametrize("offset", [(0.0, 0.006), (-0.004, 0.003)])
def test_vehicle_motion_offset_points_a_straight_drive_towards_it(offset):
    """Driving straight, an offset `(o_x, o_y)` from the chord moves the camera towards
    `(o_x, o_y, 1)`; the rotation is untouched."""
    from vid2depth.models.pose_net import vehicle_motion

    raw = torch.tensor([[5.0, -3.0, 0.8, 0.0, 0.0, 0.0]], dtype=torch.float64)
    o = torch.tensor([offset], dtype=torch.float64)
    got = vehicle_motion(raw, o)
    direction = torch.tensor([*offset, 1.0], dtype=torch.float64)
    torch.testing.assert_close(got[0, :3], 0.8 * direction / direction.norm(), atol=1e-12, rtol=0)
    torch.testing.assert_close(got[0, 3:], raw[0, 3:], atol=0, rtol=0)
    # No offset is the chord's.
    torch.testing.assert_close(vehicle_motion(raw, torch.zeros_like(o)), vehicle_motion(raw))


def test_vehicle_motion_offset_in_a_turn_is_a_small_angle_from_the_chord():
    """In a turn the offset tilts the chord by about its size (small angles): a 0.005 rad pitch
    of the body over a 0.04 rad turn, against the exact motion of a camera pitched by as much on
    its mount, to second order in the angles; the turn's own sideways lean is kept."""
    from vid2depth.geometry.pose import euler_to_rotation, mat_to_pose_vec
    from vid2depth.models.pose_net import vehicle_motion

    pitch = 0.005
    mount = torch.eye(4, dtype=torch.float64)
    mount[:3, :3] = euler_to_rotation(torch.tensor([[pitch, 0.0, 0.0]], dtype=torch.float64))[0]
    start, end = _vehicle_on_a_circle(0.0, 30.0), _vehicle_on_a_circle(0.04, 30.0)
    want = mat_to_pose_vec((torch.linalg.inv(start @ mount) @ (end @ mount))[None])[0]
    forward = mount[:3, :3].T @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    raw = want.clone()
    raw[2] = (end[:3, 3] - start[:3, 3]).norm()
    offset = (forward[:2] / forward[2])[None]
    got = vehicle_motion(raw[None], offset)[0]
    assert abs(float(got[1] - want[1])) / float(raw[2]) < 1e-4  # the pitch: 5e-3 rad through to 1e-4
    assert abs(float(got[0] - want[0])) / float(raw[2]) < 1e-4
    assert float(got[1]) / float(raw[2]) == pytest.approx(float(forward[1] / forward.norm()), abs=1e-4)


def test_travel_offset_is_the_stacks_mean_vertical_output():
    """`travel_offset="vertical"`: every pair's direction is the chord plus the mean over the
    stack's pairs of the network's `ty`; gradients reach every pair's `ty` and not its `tx`."""
    from vid2depth.models.pose_net import vehicle_motion

    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="vertical").eval()
    with torch.no_grad():
        net.pred.bias[0::6] += torch.tensor([0.3, 0.5])  # tx of the two pairs (x OUTPUT_SCALE)
        net.pred.bias[1::6] += torch.tensor([-0.2, 0.6])  # ty
        net.pred.bias[2::6] += 100.0  # about a metre per pair
    plain = PoseNet(3, WIDTH, motion_model="vehicle").eval()
    plain.load_state_dict(net.state_dict())  # the same keys
    stack = torch.rand(2, 9, 32, 96)
    got = net(stack)
    free = PoseNet(3, WIDTH).eval()
    free.load_state_dict(net.state_dict())
    raw = free(stack)
    offset = raw[..., :2].mean(dim=1, keepdim=True).expand_as(raw[..., :2]).clone()
    offset[..., 0] = 0.0
    torch.testing.assert_close(got, vehicle_motion(raw, offset))
    torch.testing.assert_close(got[..., 3:], plain(stack)[..., 3:])
    # It moved the direction, by about the mean `ty` of 0.002 rad.
    assert float((got[..., 1] - plain(stack)[..., 1]).abs().min()) > 1e-3
    got[:, 0, 1].sum().backward()  # the first pair's vertical translation
    assert all(float(net.pred.bias.grad[1 + 6 * k].abs()) > 0 for k in range(2))
    assert all(float(net.pred.bias.grad[6 * k]) == 0 for k in range(2))
    with pytest.raises(ValueError, match="travel_offset"):
        PoseNet(3, WIDTH, travel_offset="vertical")
    with pytest.raises(ValueError, match="travel_offset"):
        PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="both")


def test_vehicle_motion_runs_in_float32_under_bfloat16_autocast():
    from vid2depth.models.pose_net import vehicle_motion

    motion = torch.tensor([[0.001, 0.002, 0.9, 0.001, -0.011, 0.0005]]).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = vehicle_motion(motion)
    assert got.dtype == torch.float32
    # The chord of a -0.011 rad turn leaves at half that angle.
    assert got[0, 0].item() == pytest.approx(0.9 * math.tan(-0.011 / 2), rel=1e-2)


def test_learned_mount_turns_every_pairs_direction_by_the_same_offset():
    """`learn_mount`: one learned `(o_x, o_y)` added to every pair's offset (here beside the
    vertical travel offset); zero at the start, so a new model moves along the chord; the
    gradient reaches it, and a free or mount-less model has no such parameter."""
    from vid2depth.models.pose_net import vehicle_motion

    torch.manual_seed(0)
    net = PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="vertical", learn_mount=True).eval()
    with torch.no_grad():
        net.pred.bias[2::6] += 100.0
    plain = PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="vertical").eval()
    plain.load_state_dict({k: v for k, v in net.state_dict().items() if k != "mount"})
    stack = torch.rand(2, 9, 32, 96)
    torch.testing.assert_close(net(stack), plain(stack))  # started at zero
    with torch.no_grad():
        net.mount.copy_(torch.tensor([0.03, -0.05]))
    free = PoseNet(3, WIDTH).eval()
    free.load_state_dict(plain.state_dict())
    raw = free(stack)
    offset = raw[..., :2].mean(dim=1, keepdim=True).expand_as(raw[..., :2]).clone()
    offset[..., 0] = 0.0
    got = net(stack)
    torch.testing.assert_close(got, vehicle_motion(raw, offset + torch.tensor([0.03, -0.05])))
    direction = got[..., :3] / got[..., :3].norm(dim=-1, keepdim=True)
    assert float(direction[..., 0].min()) > 0.02  # turned right by about 0.03 rad
    got[..., 0].sum().backward()
    assert float(net.mount.grad[0].abs()) > 0
    assert "mount" not in dict(plain.named_parameters()) and "mount" not in dict(free.named_parameters())
    with pytest.raises(ValueError, match="learn_mount"):
        PoseNet(3, WIDTH, learn_mount=True)


def test_mount_angles_are_the_angles_of_a_straight_chords_direction():
    """`mount_angles_deg` by hand (one axis at a time) and against `vehicle_motion`'s translation
    of a straight drive (no rotation) with that offset."""
    from vid2depth.models.pose_net import mount_angles_deg, vehicle_motion

    right, down = mount_angles_deg(torch.tensor([math.tan(math.radians(2.0)), 0.0]))
    assert right == pytest.approx(2.0) and down == pytest.approx(0.0, abs=1e-12)
    right, down = mount_angles_deg(torch.tensor([0.0, math.tan(math.radians(-1.5))]))
    assert right == pytest.approx(0.0, abs=1e-12) and down == pytest.approx(-1.5)
    mount = torch.tensor([0.04, -0.07], dtype=torch.float64)
    t = vehicle_motion(torch.tensor([[0.0, 0.0, 1.3, 0.0, 0.0, 0.0]], dtype=torch.float64), mount[None])[0, :3]
    right, down = mount_angles_deg(mount)
    assert right == pytest.approx(math.degrees(math.atan2(t[0], t[2])))
    assert down == pytest.approx(math.degrees(math.atan2(t[1], math.hypot(t[0], t[2]))))


def test_a_vertical_mount_learns_its_vertical_angle_alone():
    """`mount_axes="vertical"`: the mount's sideways offset is not used and gets no gradient;
    its vertical one acts as with both axes."""
    torch.manual_seed(0)
    both = PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="vertical", learn_mount=True).eval()
    vertical = PoseNet(3, WIDTH, motion_model="vehicle", travel_offset="vertical", learn_mount=True,
                       mount_axes="vertical").eval()
    vertical.load_state_dict(both.state_dict())
    with torch.no_grad():
        both.mount.copy_(torch.tensor([0.0, -0.05]))
        vertical.mount.copy_(torch.tensor([0.03, -0.05]))
    stack = torch.rand(2, 9, 32, 96)
    got = vertical(stack)
    torch.testing.assert_close(got, both(stack))  # the sideways 0.03 is ignored
    got[..., :3].sum().backward()
    assert float(vertical.mount.grad[0]) == 0.0 and float(vertical.mount.grad[1].abs()) > 0
    with pytest.raises(ValueError, match="mount_axes"):
        PoseNet(3, WIDTH, motion_model="vehicle", learn_mount=True, mount_axes="sideways")
