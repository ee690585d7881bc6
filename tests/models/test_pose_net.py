import pytest
import torch

from vid2depth.models.pose_net import OUTPUT_SCALE, PoseNet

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


@pytest.mark.parametrize("norm, layer", [("batch", torch.nn.BatchNorm2d), ("group", torch.nn.GroupNorm), ("none", torch.nn.Identity)])
def test_norm_choices(norm, layer):
    net = PoseNet(3, WIDTH, norm=norm)
    blocks = list(net.convs)
    assert all(isinstance(block[1], layer) for block in blocks)
    # A conv has a bias exactly when no normaliser follows it.
    assert all((block[0].bias is not None) == (norm == "none") for block in blocks)
    with pytest.raises(ValueError, match="norm must be one of"):
        PoseNet(3, WIDTH, norm="layer")


@pytest.mark.parametrize("norm", ["group", "none"])
def test_without_batch_norm_training_and_eval_mode_agree(norm):
    # Per-example normalisation: what a batch of 4 sees in training is what one stack sees at test time.
    torch.manual_seed(2)
    net = PoseNet(3, WIDTH, norm=norm)
    stacks = torch.rand(4, 9, 32, 32)
    with torch.no_grad():
        trained = net.train()(stacks)
        torch.testing.assert_close(net.eval()(stacks[:1]), trained[:1])
