"""The ego-motion tower: a stack of N frames to the N - 1 rigid motions between neighbours."""

from __future__ import annotations

import torch
from torch import nn

from vid2depth.geometry.shapes import check_shape
from vid2depth.models.blocks import NORMS, conv_bn_relu, init_weights, normalize_image, scaled_channels

CHANNELS = (16, 32, 64, 128, 256, 256, 256)
KERNELS = (7, 5, 3, 3, 3, 3, 3)
POSE_VEC_SIZE = 6
OUTPUT_SCALE = 0.01
"""SfMLearner found that scaling the prediction by a small constant helps training; the release
kept it. It makes the initial motions near zero, i.e. near the identity transform."""


class PoseNet(nn.Module):
    """Ego-motion network.

    Args:
        num_frames: frames `N` in the stack (>= 2).
        width: channel multiplier for every conv but the prediction (1.0 is the paper's widths).
        norm: normalisation after every conv but the prediction, one of `NORMS` ("batch" is the
            paper's).
    """

    def __init__(self, num_frames: int = 3, width: float = 1.0, norm: str = "batch") -> None:
        super().__init__()
        if num_frames < 2:
            raise ValueError(f"PoseNet needs at least 2 frames, got num_frames={num_frames}")
        if norm not in NORMS:
            raise ValueError(f"PoseNet norm must be one of {NORMS}, got {norm!r}")
        self.num_frames = num_frames
        layers = []
        in_ch = 3 * num_frames
        for channels, kernel in zip(CHANNELS, KERNELS):
            out_ch = scaled_channels(channels, width)
            layers.append(conv_bn_relu(in_ch, out_ch, kernel, 2, norm))
            in_ch = out_ch
        self.convs = nn.Sequential(*layers)
        self.pred = nn.Conv2d(in_ch, POSE_VEC_SIZE * (num_frames - 1), 1)
        init_weights(self)

    def forward(self, stack: torch.Tensor) -> torch.Tensor:
        """Motion between each pair of neighbouring frames.

        Args:
            stack: `(B, 3N, H, W)`, the N RGB frames in `[0, 1]` concatenated on channels in
                sequence order.
        Returns:
            `(B, N - 1, 6)`; vector `k` is `(tx, ty, tz, rx, ry, rz)` of `T_k_{k+1}`, which maps
            points of frame `k + 1` into frame `k` (docs/conventions.md).
        """
        check_shape(stack, ("B", 3 * self.num_frames, "H", "W"), "frame stack")
        pred = self.pred(self.convs(normalize_image(stack)))  # (B, 6 (N-1), h, w)
        motion = pred.mean(dim=(2, 3))
        return OUTPUT_SCALE * motion.view(-1, self.num_frames - 1, POSE_VEC_SIZE)
