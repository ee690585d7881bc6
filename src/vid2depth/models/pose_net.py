"""The ego-motion tower: a stack of N frames to the N - 1 rigid motions between neighbours."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vid2depth.config import UNKNOWN_CAMERA_HFOV_DEG
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape
from vid2depth.models.blocks import NORMS, conv_bn_relu, init_weights, normalize_image, scaled_channels

CHANNELS = (16, 32, 64, 128, 256, 256, 256)
KERNELS = (7, 5, 3, 3, 3, 3, 3)
POSE_VEC_SIZE = 6
OUTPUT_SCALE = 0.01
"""SfMLearner found that scaling the prediction by a small constant helps training; the release
kept it. It makes the initial motions near zero, i.e. near the identity transform."""

PRINCIPAL_POINT_RANGE = 0.1
"""The learned principal point stays within this fraction of the image size of the centre
(real lenses are within a few per cent; KITTI's cy is 3.8 % off)."""

INTRINSICS_OUTPUT_SCALE = 0.01
"""The head's linear output is scaled by this before the softplus and tanh, as the motions are by
`OUTPUT_SCALE`: Adam moves each of the bottleneck's weights by about the learning rate per
step, which unscaled moved the focal length by 5 % per step, while depth and motion are still
random and the loss prefers a shorter focal (smaller flow); measured on the park world."""


class IntrinsicsHead(nn.Module):
    """The camera's intrinsics from the ego-motion tower's bottleneck (Gordon et al., ICCV 2019).

    A linear layer on the spatially averaged bottleneck, times `INTRINSICS_OUTPUT_SCALE`, gives
    four numbers `z`:

        fx = f0 softplus(z0) / softplus(0),   cx = (W - 1) / 2 + PRINCIPAL_POINT_RANGE W tanh(z2),
        fy = f0 softplus(z1) / softplus(0),   cy = (H - 1) / 2 + PRINCIPAL_POINT_RANGE H tanh(z3),

    with `f0 = (W / 2) / tan(UNKNOWN_CAMERA_HFOV_DEG / 2)`, so that the freshly built head (zero
    weights and biases) starts at that field of view with square pixels and the centred
    principal point, for any frame size. Both focal lengths scale with the width: Gordon et al.
    multiply fy by the height, which starts square pixels only for one aspect ratio.
    """

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, 4)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    # A bfloat16 focal length would be quantised to 0.4 %; the head is 4 outputs, so it runs in float32.
    @float32_island
    def forward(self, features: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Intrinsics of `height x width` frames, one per example.

        Args:
            features: `(B, C, h, w)` bottleneck.
        Returns:
            `(B, 3, 3)`.
        """
        check_shape(features, ("B", self.linear.in_features, "h", "w"), "features")
        z = INTRINSICS_OUTPUT_SCALE * self.linear(features.mean(dim=(2, 3)))  # (B, 4)
        f0 = (width / 2.0) / math.tan(math.radians(UNKNOWN_CAMERA_HFOV_DEG) / 2.0)
        focal = f0 * F.softplus(z[:, :2]) / math.log(2.0)  # (B, 2): fx, fy; softplus(0) = log 2
        size = z.new_tensor([width, height])
        centre = (size - 1) / 2 + PRINCIPAL_POINT_RANGE * size * torch.tanh(z[:, 2:])  # (B, 2): cx, cy
        K = torch.zeros(z.shape[0], 3, 3, dtype=z.dtype, device=z.device)
        K[:, 0, 0], K[:, 1, 1] = focal[:, 0], focal[:, 1]
        K[:, 0, 2], K[:, 1, 2] = centre[:, 0], centre[:, 1]
        K[:, 2, 2] = 1.0
        return K


class PoseNet(nn.Module):
    """Ego-motion network.

    Args:
        num_frames: frames `N` in the stack (>= 2).
        width: channel multiplier for every conv but the prediction (1.0 is the paper's widths).
        norm: normalisation after every conv but the prediction, one of `NORMS` ("batch" is the
            paper's).
        learn_intrinsics: also build an `IntrinsicsHead` on the bottleneck.
    """

    def __init__(
        self, num_frames: int = 3, width: float = 1.0, norm: str = "batch", learn_intrinsics: bool = False
    ) -> None:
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
        # Built after the initialisation, which it leaves alone (and which then draws the same
        # random numbers as without it).
        self.intrinsics = IntrinsicsHead(in_ch) if learn_intrinsics else None

    def forward(
        self, stack: torch.Tensor, with_intrinsics: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Motion between each pair of neighbouring frames (and the camera's intrinsics).

        Args:
            stack: `(B, 3N, H, W)`, the N RGB frames in `[0, 1]` concatenated on channels in
                sequence order.
            with_intrinsics: also return the `IntrinsicsHead`'s prediction (a keyword of
                `forward`, so that DistributedDataParallel sees the head's gradients).
        Returns:
            `(B, N - 1, 6)`; vector `k` is `(tx, ty, tz, rx, ry, rz)` of `T_k_{k+1}`, which maps
            points of frame `k + 1` into frame `k` (docs/conventions.md). With `with_intrinsics`,
            `(motion, K)` with K `(B, 3, 3)` of the `H x W` frames.
        """
        dims = check_shape(stack, ("B", 3 * self.num_frames, "H", "W"), "frame stack")
        if with_intrinsics and self.intrinsics is None:
            raise ValueError("this PoseNet was built without learn_intrinsics, so it predicts no intrinsics")
        features = self.convs(normalize_image(stack))  # (B, C, h, w)
        pred = self.pred(features)  # (B, 6 (N-1), h, w)
        motion = OUTPUT_SCALE * pred.mean(dim=(2, 3)).view(-1, self.num_frames - 1, POSE_VEC_SIZE)
        if not with_intrinsics:
            return motion
        return motion, self.intrinsics(features, dims["H"], dims["W"])
