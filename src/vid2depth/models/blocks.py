"""The few building blocks both towers share: conv + batch norm + ReLU, width scaling, init.

Batch norm follows the release's slim defaults where they matter (epsilon 1e-3, no conv bias
before a normaliser) but uses PyTorch's running-average momentum of 0.1: slim's decay of 0.999
needs thousands of steps before the running statistics mean anything, and the release sidestepped
that by running batch norm in training mode at test time, which this project does not do.
"""

from __future__ import annotations

import torch
from torch import nn

BATCH_NORM_EPS = 1e-3
BATCH_NORM_MOMENTUM = 0.1


def scaled_channels(channels: int, width: float) -> int:
    """Channels of a layer under a width multiplier; never fewer than one."""
    if not width > 0:
        raise ValueError(f"width multiplier must be > 0, got {width}")
    return max(1, int(round(channels * width)))


NORMS = ("batch", "none")
"""Normalisation after a conv: batch norm (the paper's) or none (the conv gets a bias instead)."""


def _norm(channels: int, norm: str) -> nn.Module:
    if norm == "batch":
        return nn.BatchNorm2d(channels, eps=BATCH_NORM_EPS, momentum=BATCH_NORM_MOMENTUM)
    if norm == "none":
        return nn.Identity()
    raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")


def conv_bn_relu(
    in_channels: int, out_channels: int, kernel_size: int, stride: int, norm: str = "batch"
) -> nn.Sequential:
    """A "SAME"-padded conv: with odd kernels the output size is `ceil(input / stride)`.

    `norm` is one of `NORMS`; without one the conv has a bias instead.
    """
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=kernel_size // 2, bias=norm == "none"),
        _norm(out_channels, norm),
        nn.ReLU(inplace=True),
    )


def upconv_bn_relu(in_channels: int, out_channels: int, norm: str = "batch") -> nn.Sequential:
    """3x3 transposed conv with stride 2 that exactly doubles height and width (TF "SAME")."""
    return nn.Sequential(
        nn.ConvTranspose2d(
            in_channels, out_channels, 3, stride=2, padding=1, output_padding=1, bias=norm == "none"
        ),
        _norm(out_channels, norm),
        nn.ReLU(inplace=True),
    )


def conv_of_concat(block: nn.Sequential, features: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
    """`block(torch.cat([features, extra], dim=1))` for a `conv_bn_relu` block, without the concatenation.

    The conv is split over its input channels, `conv(features, W[:, :C]) + conv(extra, W[:, C:])`,
    the same weights and the same result within rounding. The decoder's stages that take a
    coarser disparity see 17, 65 and 129 channels; oneDNN's bfloat16 kernels work on blocks of 16
    input channels, so such a count pads to the next block, and the padded concatenation is
    reordered into blocks forward and backward. Split, the 16, 64 and 128 feature channels fill
    whole blocks. Measured at 128x416 on a 2-core AMD EPYC (AVX512-BF16, no AMX), 1 thread:
    channels_last inference about 20 % faster per image in bf16 and 10-20 % in float32; a
    contiguous training step within noise (+-3 %).

    Args:
        block: `conv_bn_relu(C + E, ...)`, a stride-1 conv first.
        features: `(B, C, H, W)`; extra: `(B, E, H, W)`.
    """
    conv, rest = block[0], block[1:]
    channels = features.shape[1]
    if conv.in_channels != channels + extra.shape[1]:
        raise ValueError(
            f"the conv takes {conv.in_channels} channels, got {channels} + {extra.shape[1]}"
        )
    out = conv._conv_forward(features, conv.weight[:, :channels], conv.bias)
    out = out + conv._conv_forward(extra, conv.weight[:, channels:], None)
    return rest(out)


def init_weights(module: nn.Module) -> None:
    """Glorot-uniform conv weights and zero biases, the slim defaults the release trained with."""
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.xavier_uniform_(layer.weight)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)


def normalize_image(image: torch.Tensor) -> torch.Tensor:
    """Images in `[0, 1]` to the `[-1, 1]` the networks see.

    SfMLearner's networks saw `[-1, 1]`; the vid2depth release fed `[0, 1]`. Batch norm right
    after the first conv removes the offset either way, except at the zero-padded borders, where
    `-1`-centred inputs make padding look like mid-grey rather than black.
    """
    return image * 2.0 - 1.0
