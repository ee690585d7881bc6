"""The depth tower: DispNet (SfMLearner's, as the release used it), one image to four disparities.

Encoder: seven stages, each a stride-2 conv then a stride-1 conv. Decoder: per stage a stride-2
transposed conv, concatenated with the matching encoder skip, then a 3x3 conv. The four finest
decoder stages end in a disparity head `10 * sigmoid(conv3x3) + 0.01`; each coarser disparity is
upsampled and concatenated into the next stage.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vid2depth.geometry.shapes import check_shape
from vid2depth.models.blocks import (
    conv_bn_relu,
    conv_of_concat,
    init_weights,
    normalize_image,
    scaled_channels,
    upconv_bn_relu,
)

ENCODER_CHANNELS = (32, 64, 128, 256, 512, 512, 512)
ENCODER_KERNELS = (7, 5, 3, 3, 3, 3, 3)
DECODER_CHANNELS = (512, 512, 256, 128, 64, 32, 16)
"""Decoder stages from the coarsest (1/64 of the input) to the finest (full resolution)."""
NUM_SCALES = 4
"""Disparity heads sit on the last four decoder stages: 1/8, 1/4, 1/2 and 1/1 of the input."""
DISP_SCALE = 10.0
MIN_DISP = 0.01
"""Disparity lies in (0.01, 10.01), so depth lies in (0.1, 100) in the network's units."""


def disp_to_depth(disp: torch.Tensor) -> torch.Tensor:
    """Depth from disparity, `depth = 1 / disp` (the only place the two are converted)."""
    return 1.0 / disp


class DisparityHead(nn.Module):
    """3x3 conv to one channel, squashed into `(MIN_DISP, MIN_DISP + DISP_SCALE)`; no batch norm."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return DISP_SCALE * torch.sigmoid(self.conv(x)) + MIN_DISP


def _resize_to(x: torch.Tensor, size: torch.Size, mode: str) -> torch.Tensor:
    if x.shape[-2:] == size:
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest")
    # align_corners=False is the pixel-centre rule of docs/conventions.md.
    return F.interpolate(x, size=size, mode=mode, align_corners=False)


class DepthNet(nn.Module):
    """Single-image disparity network.

    Args:
        width: channel multiplier for every layer (1.0 is the paper's widths); the heads always
            have one channel.
        batch_norm: batch norm after every conv but the heads (the paper's); without it the
            convs have biases.

    Any input size works: stride-2 convs give `ceil(H / 2)`, and an upsampled map whose size
    differs from its skip after uneven halving is resized to the skip (nearest, as the release).
    """

    def __init__(self, width: float = 1.0, batch_norm: bool = True) -> None:
        super().__init__()
        norm = "batch" if batch_norm else "none"
        enc = [scaled_channels(c, width) for c in ENCODER_CHANNELS]
        dec = [scaled_channels(c, width) for c in DECODER_CHANNELS]
        num_stages = len(enc)

        self.encoder = nn.ModuleList()
        in_ch = 3
        for out_ch, kernel in zip(enc, ENCODER_KERNELS):
            self.encoder.append(
                nn.Sequential(
                    conv_bn_relu(in_ch, out_ch, kernel, 2, norm),
                    conv_bn_relu(out_ch, out_ch, kernel, 1, norm),
                )
            )
            in_ch = out_ch

        # Decoder stage i works at 1/2^(num_stages - 1 - i) of the input; its skip is the encoder
        # output at that size, except the full-resolution stage, which has none.
        skips = list(reversed(enc[:-1])) + [0]
        first_head = num_stages - NUM_SCALES
        self.upconvs = nn.ModuleList()
        self.iconvs = nn.ModuleList()
        self.heads = nn.ModuleList()
        in_ch = enc[-1]
        for i, (out_ch, skip_ch) in enumerate(zip(dec, skips)):
            self.upconvs.append(upconv_bn_relu(in_ch, out_ch, norm))
            coarser_disp = 1 if i > first_head else 0
            self.iconvs.append(conv_bn_relu(out_ch + skip_ch + coarser_disp, out_ch, 3, 1, norm))
            if i >= first_head:
                self.heads.append(DisparityHead(out_ch))
            in_ch = out_ch
        init_weights(self)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """Disparities of one image at four scales.

        Args:
            image: `(B, 3, H, W)` RGB in `[0, 1]`.
        Returns:
            `[disp_0, disp_1, disp_2, disp_3]`, `disp_s` of shape `(B, 1, ceil(H / 2^s), ceil(W / 2^s))`
            (exactly `H / 2^s` when `H` is divisible by 8), values in `(0.01, 10.01)`.
        """
        check_shape(image, ("B", 3, "H", "W"), "image")
        x = normalize_image(image)
        features = []
        for stage in self.encoder:
            x = stage(x)
            features.append(x)
        # Skips for the decoder stages, coarse to fine; the finest stage aims at the input size.
        skips: list[torch.Tensor | None] = list(reversed(features[:-1])) + [None]
        sizes = [f.shape[-2:] for f in reversed(features[:-1])] + [image.shape[-2:]]

        disps: list[torch.Tensor] = []
        first_head = len(self.upconvs) - NUM_SCALES
        x = features[-1]
        for i, (upconv, iconv) in enumerate(zip(self.upconvs, self.iconvs)):
            up = _resize_to(upconv(x), sizes[i], mode="nearest")
            features = up if skips[i] is None else torch.cat([up, skips[i]], dim=1)
            if disps:
                x = conv_of_concat(iconv, features, _resize_to(disps[-1], sizes[i], mode="bilinear"))
            else:
                x = iconv(features)
            if i >= first_head:
                disps.append(self.heads[i - first_head](x))
        return disps[::-1]
