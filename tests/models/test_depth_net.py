import pytest
import torch

from vid2depth.models.blocks import scaled_channels
from vid2depth.models.depth_net import DISP_SCALE, MIN_DISP, DepthNet, disp_to_depth
from vid2depth.models.pose_net import PoseNet

WIDTH = 0.125  # 4 .. 64 channels: the architecture of the paper at a size the CPU tests afford


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return DepthNet(width=WIDTH)


@pytest.mark.parametrize("height, width", [(32, 96), (64, 208), (128, 416)])
def test_four_scales_halving_from_full_resolution(net, height, width):
    disps = net(torch.rand(2, 3, height, width))
    assert [tuple(d.shape) for d in disps] == [(2, 1, height // 2**s, width // 2**s) for s in range(4)]


@pytest.mark.parametrize("height, width", [(30, 90), (33, 97), (5, 7)])
def test_uneven_sizes_round_up_at_each_halving(net, height, width):
    disps = net(torch.rand(2, 3, height, width))
    expected = [(height, width)]
    for _ in range(3):
        expected.append((-(-expected[-1][0] // 2), -(-expected[-1][1] // 2)))
    assert [tuple(d.shape[-2:]) for d in disps] == expected


@pytest.mark.parametrize("batch", [1, 3])
def test_batch_sizes_in_eval_mode(net, batch):
    net.eval()
    try:
        disps = net(torch.rand(batch, 3, 32, 64))
    finally:
        net.train()
    assert all(d.shape[0] == batch for d in disps)


def test_disparity_range_even_for_extreme_inputs(net):
    images = torch.cat([torch.zeros(1, 3, 32, 96), torch.ones(1, 3, 32, 96), torch.rand(1, 3, 32, 96)])
    for disp in net(images):
        assert torch.isfinite(disp).all()
        assert disp.min() >= MIN_DISP
        assert disp.max() <= MIN_DISP + DISP_SCALE


def test_heads_saturate_at_the_documented_bounds():
    net = DepthNet(width=WIDTH).eval()
    image = torch.rand(1, 3, 16, 16)
    for sign, bound in ((1.0, MIN_DISP + DISP_SCALE), (-1.0, MIN_DISP)):
        with torch.no_grad():
            for head in net.heads:
                head.conv.weight.zero_()
                head.conv.bias.fill_(sign * 100.0)
        for disp in net(image):
            torch.testing.assert_close(disp, torch.full_like(disp, bound))


def test_disp_to_depth_is_the_reciprocal():
    disp = torch.tensor([0.01, 0.5, 2.0, 10.01])
    torch.testing.assert_close(disp_to_depth(disp), torch.tensor([100.0, 2.0, 0.5, 1 / 10.01]))


def test_paper_widths_by_default():
    net = DepthNet()
    encoder_out = [stage[1][0].out_channels for stage in net.encoder]
    decoder_out = [iconv[0].out_channels for iconv in net.iconvs]
    assert encoder_out == [32, 64, 128, 256, 512, 512, 512]
    assert [stage[0][0].kernel_size[0] for stage in net.encoder] == [7, 5, 3, 3, 3, 3, 3]
    assert decoder_out == [512, 512, 256, 128, 64, 32, 16]
    assert len(net.heads) == 4
    # SfMLearner's DispNet has 31.6 M parameters; batch norm's affine pairs account for the rest.
    assert sum(p.numel() for p in net.parameters()) == pytest.approx(31.6e6, rel=0.01)


def test_width_multiplier_scales_every_layer_but_the_heads():
    net = DepthNet(width=0.5)
    assert [stage[0][0].out_channels for stage in net.encoder] == [16, 32, 64, 128, 256, 256, 256]
    assert all(head.conv.out_channels == 1 for head in net.heads)
    assert scaled_channels(16, 0.01) == 1
    with pytest.raises(ValueError, match="width"):
        DepthNet(width=0.0)


def test_input_is_normalised_to_plus_minus_one():
    # A first conv that sums its input: a black image in [0, 1] is -1 everywhere inside.
    net = DepthNet(width=WIDTH).eval()
    seen = {}
    net.encoder[0][0][0].register_forward_hook(lambda m, args, out: seen.update(x=args[0]))
    net(torch.zeros(1, 3, 8, 8))
    torch.testing.assert_close(seen["x"], -torch.ones(1, 3, 8, 8))


def test_batch_norm_uses_batch_statistics_in_training_and_running_ones_in_eval():
    torch.manual_seed(1)
    net = DepthNet(width=WIDTH)
    a, b = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    before = net.encoder[0][0][1].running_mean.clone()
    alone = net(torch.cat([a, a]))[0][:1]
    mixed = net(torch.cat([a, b]))[0][:1]
    assert not torch.allclose(alone, mixed)  # train mode: the batch changes the output
    assert not torch.equal(before, net.encoder[0][0][1].running_mean)  # running stats updated

    net.eval()
    frozen = net.encoder[0][0][1].running_mean.clone()
    with torch.no_grad():
        alone = net(a)[0]
        mixed = net(torch.cat([a, b]))[0][:1]
    torch.testing.assert_close(alone, mixed)  # eval mode: each image on its own
    assert torch.equal(frozen, net.encoder[0][0][1].running_mean)


def test_each_scale_reaches_the_encoder_and_all_scales_reach_every_parameter(net):
    for s in range(4):
        net.zero_grad()
        net(torch.rand(2, 3, 32, 64))[s].mean().backward()
        assert net.heads[3 - s].conv.weight.grad.abs().sum() > 0
        assert net.encoder[0][0][0].weight.grad.abs().sum() > 0
    net.zero_grad()
    sum(d.mean() for d in net(torch.rand(2, 3, 32, 64))).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_glorot_init_and_no_conv_bias_before_batch_norm():
    net = DepthNet(width=WIDTH)
    conv = net.encoder[1][0][0]
    fan_in = conv.in_channels * 25
    fan_out = conv.out_channels * 25
    bound = (6 / (fan_in + fan_out)) ** 0.5
    assert conv.bias is None
    assert conv.weight.abs().max() <= bound
    assert conv.weight.abs().max() > 0.9 * bound
    assert torch.equal(net.heads[0].conv.bias, torch.zeros(1))


@pytest.mark.parametrize("shape", [(3, 32, 32), (1, 1, 32, 32), (1, 4, 32, 32)])
def test_bad_input_shape_raises(net, shape):
    with pytest.raises(ValueError, match="image"):
        net(torch.rand(*shape))


def _round_to_tf32(x: torch.Tensor) -> torch.Tensor:
    """Float32 rounded to TF32's 10 mantissa bits (of float32's 23): what a TF32 convolution
    multiplies, before it accumulates in float32."""
    bits = x.contiguous().view(torch.int32)
    return ((bits + 0x1000) & ~0x1FFF).view(torch.float32)


def test_tf32_convolutions_exceed_a_float32_tolerance():
    # Why the CUDA comparison below turns TF32 off: emulated on the CPU, TF32 convolutions move
    # the outputs well past its 1e-4 tolerance (by 4.2e-3 at scale 0, 255 of 6144 values).
    torch.manual_seed(2)
    net = DepthNet(width=WIDTH).eval()
    image = torch.rand(2, 3, 32, 96)
    with torch.no_grad():
        exact = net(image)
        for conv in (m for m in net.modules() if isinstance(m, torch.nn.Conv2d)):
            conv.weight.copy_(_round_to_tf32(conv.weight))
            conv.register_forward_pre_hook(lambda module, inputs: tuple(_round_to_tf32(x) for x in inputs))
        tf32 = net(image)
    assert max(float((a - b).abs().max()) for a, b in zip(exact, tf32)) > 1e-4


def test_no_tf32_fixture_turns_tf32_off(no_tf32):
    assert not torch.backends.cudnn.allow_tf32 and not torch.backends.cuda.matmul.allow_tf32


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_forward_matches_cpu_in_eval_mode(no_tf32):
    torch.manual_seed(2)
    net = DepthNet(width=WIDTH).eval()
    image = torch.rand(2, 3, 32, 96)
    with torch.no_grad():
        cpu = net(image)
        gpu = net.cuda()(image.cuda())
    for c, g in zip(cpu, gpu):
        torch.testing.assert_close(g.cpu(), c, atol=1e-4, rtol=1e-4)


def test_without_batch_norm_convs_have_biases_and_outputs_keep_their_shapes():
    net = DepthNet(width=WIDTH, batch_norm=False)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    convs = [m for m in net.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    assert all(c.bias is not None for c in convs)
    disps = net(torch.rand(2, 3, 64, 208))
    assert [tuple(d.shape) for d in disps] == [(2, 1, 64 // 2**s, 208 // 2**s) for s in range(4)]
    pose = PoseNet(3, WIDTH, norm="none")
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in pose.modules())
    assert pose(torch.rand(2, 9, 64, 208)).shape == (2, 2, 6)

