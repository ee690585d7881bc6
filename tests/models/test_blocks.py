import pytest
import torch

from vid2depth.models.blocks import conv_bn_relu, conv_of_concat


@pytest.mark.parametrize("norm", ["batch", "none"])
@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last])
def test_conv_of_concat_equals_the_block_on_the_concatenation(norm, memory_format):
    torch.manual_seed(0)
    block = conv_bn_relu(6 + 1, 5, 3, 1, norm).double().to(memory_format=memory_format)
    if norm == "none":
        torch.nn.init.uniform_(block[0].bias)
    features = torch.randn(2, 6, 7, 9, dtype=torch.float64).contiguous(memory_format=memory_format)
    extra = torch.rand(2, 1, 7, 9, dtype=torch.float64)
    inputs = [features.requires_grad_(), extra.requires_grad_()]
    weights = torch.rand(2, 5, 7, 9, dtype=torch.float64)

    def outputs_and_grads(fn):
        out = fn()
        grads = torch.autograd.grad((out * weights).sum(), [*inputs, *block.parameters()])
        return [out, *grads]

    split = outputs_and_grads(lambda: conv_of_concat(block, features, extra))
    reference = outputs_and_grads(lambda: block(torch.cat([features, extra], dim=1)))
    for ours, expected in zip(split, reference):
        torch.testing.assert_close(ours, expected, atol=1e-12, rtol=0)


def test_conv_of_concat_checks_the_channel_count():
    block = conv_bn_relu(6 + 1, 5, 3, 1)
    with pytest.raises(ValueError, match="7 channels, got 6 \\+ 2"):
        conv_of_concat(block, torch.rand(1, 6, 4, 4), torch.rand(1, 2, 4, 4))
