"""The ego-motion tower: a stack of N frames to the N - 1 rigid motions between neighbours."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vid2depth.config import UNKNOWN_CAMERA_HFOV_DEG
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape
from vid2depth.models.blocks import NORMS, conv_bn_relu, init_weights, normalize_image, scaled_channels

CHANNELS = (16, 32, 64, 128, 256, 256, 256)
KERNELS = (7, 5, 3, 3, 3, 3, 3)
POSE_VEC_SIZE = 6
OUTPUT_SCALE = 0.01
"""SfMLearner found that scaling the prediction by a small constant helps training; the release
kept it. It makes the initial motions near zero, i.e. near the identity transform."""

NORMAL_FLOW_BLURS = (1, 3, 7)
"""Box-blur sizes (pixels) of the grey images whose normal flow the affine inputs add to the stack:
the unblurred images measure shifts of about a pixel, the blurred ones shifts up to a few pixels."""

NORMAL_FLOW_EPS = 1e-4
"""Added to the squared gradient (grey levels in [0, 1] per pixel) before dividing by it, so that
flat regions give no flow rather than noise."""

NORMAL_FLOW_LIMIT = 4.0
"""Normal flow is clipped to this many pixels (where the gradient is weak it is unreliable)."""

AFFINE_RIDGE = 1e-3
"""Ridge of the affine flow fit, relative to the mean diagonal of its normal equations: an image
without texture along some direction gives that direction's parameters ~0, not noise."""

MOTION_FEATURES = ("stack", "affine_flow", "refined_affine_flow")
"""What the ego-motion network sees: "stack", the frames concatenated on channels (the paper's and
SfMLearner's); "affine_flow", the stack with, for each neighbouring pair and blur of
`NORMAL_FLOW_BLURS`, the two channels of its normal flow (`normal_flow`) added before the convs,
and, for each neighbouring pair and level of `AFFINE_LEVELS`, the whole image's least-squares affine
flow (`affine_flow`), which a linear layer of its own (`AFFINE_OUTPUT_SCALE`) adds to the convs'
predicted rotations; "refined_affine_flow", "affine_flow" with one more level, the coarse-to-fine
fit `refined_affine_flow`, which measures image motions of many pixels."""
AFFINE_INPUTS = ("affine_flow", "refined_affine_flow")
"""The `MOTION_FEATURES` with the normal flows and the affine-flow layer."""

MOTION_MODELS = ("free", "vehicle")
"""How the network's six outputs become a motion: "free", each component on its own (the paper's);
"vehicle", the translation's direction follows from the rotation as for a camera on a car
(`vehicle_motion`)."""
TRAVEL_OFFSETS = ("none", "vertical")
"""`PoseNet` `travel_offset` choices: whether the network's vertical output `ty` turns the
vehicle's direction of travel up or down from its chord ("vertical": the body's pitch on its
suspension, a camera mounted pitched) or not ("none")."""
MOUNT_AXES = ("both", "vertical")
"""`PoseNet` `mount_axes` choices: the learned mount's sideways and vertical offsets, or the vertical alone."""

AFFINE_LEVELS = ((1, 1), (1, 3), (1, 7), (4, 1), (4, 3))
"""The `(pool, blur)` pairs at which "affine_flow" fits each neighbour pair: the image averaged
over `pool` x `pool` pixels, then box-blurred by `blur`. The linearised fit measures shifts up to
a pixel or two of the image it sees, so the 4x-pooled levels reach the 2-3 degrees between frames
of a hand-held ride at a stride of 3 (about 9 pixels at 208 across), and the full-resolution ones
measure a car's turns to a fraction of a pixel."""

REFINE_LEVELS = ((8, 3), (4, 3), (2, 1), (1, 1))
"""The `(pool, blur)` steps of `refined_affine_flow`, coarse to fine: each fits what is left after
warping by the motion measured so far. The 8x-pooled first step takes motions of up to about ten
pixels (a hand-held ride's turn at a stride of 3 and more); the last refines at full resolution."""

REFINED_LIMIT = 32.0
"""`refined_affine_flow`'s parameters are clipped to this many pixels (a fit on a nearly
textureless image could otherwise return anything)."""

AFFINE_OUTPUT_SCALE = 0.1
"""The "affine_flow" input's linear layer maps pixels to the rotation through this factor, and
starts at zero. A rotation of theta moves the image by about f theta pixels, so the weight that
turns the shift into a rotation is 1 / (f AFFINE_OUTPUT_SCALE), ~0.1 for f of 100 to 300 pixels:
a few dozen Adam steps of 1e-3 from zero (measured: with the flows scaled as the images, into
the convs' prediction under `OUTPUT_SCALE`, the weight had to grow to ~3 and the network
measured half a rotation after 400 steps)."""

GLOBAL_INTRINSICS_SCALE = 1.0
"""The global camera's vector is scaled by this: Adam moves it by about the learning rate per
step, so at 1e-3 the focal length moves by at most ~0.07 % a step (~40 % in 600 steps), where the
feature head's many weights move its output by the sum of their steps."""

PRINCIPAL_POINT_RANGE = 0.1
"""The learned principal point stays within this fraction of the image size of the centre
(real lenses are within a few per cent; KITTI's cy is 3.8 % off)."""

INTRINSICS_OUTPUT_SCALE = 0.01
"""The head's linear output is scaled by this before the softplus and tanh, as the motions are by
`OUTPUT_SCALE`: Adam moves each of the bottleneck's weights by about the learning rate per
step, which unscaled moved the focal length by 5 % per step, while depth and motion are still
random and the loss prefers a shorter focal (smaller flow); measured on the park world."""


INTRINSICS_HEADS = ("features", "global")
"""`model.intrinsics_head`: the camera predicted from the bottleneck (Gordon et al.) or one learned
camera for the whole training data."""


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

    With `from_features=False` (`model.intrinsics_head="global"`) the four numbers are one learned
    vector times `GLOBAL_INTRINSICS_SCALE`, the same for every example: the camera of the whole
    training video, which no change of the bottleneck's features moves. With `square_pixels`
    (`model.square_pixels`) fy is fx: the frames' few rows hardly determine a focal length of
    their own (the rotation's flow grows as `(v - cy)^2 / f`, and `v - cy` is at most half the
    height).
    """

    def __init__(self, in_channels: int, from_features: bool = True, square_pixels: bool = False) -> None:
        super().__init__()
        self.square_pixels = square_pixels
        self.linear = nn.Linear(in_channels, 4) if from_features else None
        self.camera = None if from_features else nn.Parameter(torch.zeros(4))
        if self.linear is not None:
            nn.init.zeros_(self.linear.weight)
            nn.init.zeros_(self.linear.bias)
        self.in_channels = in_channels

    # A bfloat16 focal length would be quantised to 0.4 %; the head is 4 outputs, so it runs in float32.
    @float32_island
    def forward(self, features: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Intrinsics of `height x width` frames, one per example.

        Args:
            features: `(B, C, h, w)` bottleneck.
        Returns:
            `(B, 3, 3)`.
        """
        check_shape(features, ("B", self.in_channels, "h", "w"), "features")
        # The weights too (bfloat16 in a bf16 `InferenceNet`, which runs the head with
        # `model.focal_relative_motion`); a no-op in training, where they are float32.
        if self.camera is not None:
            z = (GLOBAL_INTRINSICS_SCALE * self.camera.float()).expand(features.shape[0], 4)
        else:
            weight, bias = self.linear.weight.float(), self.linear.bias.float()
            z = INTRINSICS_OUTPUT_SCALE * F.linear(features.mean(dim=(2, 3)), weight, bias)  # (B, 4)
        focal = start_focal(width) * F.softplus(z[:, :2]) / math.log(2.0)  # (B, 2): fx, fy; softplus(0) = log 2
        if self.square_pixels:
            focal = focal[:, :1].expand(-1, 2)  # fy = fx (z1 unused)
        size = z.new_tensor([width, height])
        centre = (size - 1) / 2 + PRINCIPAL_POINT_RANGE * size * torch.tanh(z[:, 2:])  # (B, 2): cx, cy
        K = torch.zeros(z.shape[0], 3, 3, dtype=z.dtype, device=z.device)
        K[:, 0, 0], K[:, 1, 1] = focal[:, 0], focal[:, 1]
        K[:, 0, 2], K[:, 1, 2] = centre[:, 0], centre[:, 1]
        K[:, 2, 2] = 1.0
        return K


def start_focal(width: int) -> float:
    """`f0`, the focal length (pixels) of a fresh `IntrinsicsHead` for frames `width` wide."""
    return (width / 2.0) / math.tan(math.radians(UNKNOWN_CAMERA_HFOV_DEG) / 2.0)


def focal_relative(motion: torch.Tensor, K: torch.Tensor, f0: float) -> torch.Tensor:
    """Metric motions from a network's output read in units of the learned focal length.

    A sideways translation `tx` moves a pixel by `fx tx / Z` and a yaw `ry` by about `fx ry`;
    `ty` and the pitch `rx` likewise with `fy`; `tz` and the roll `rz` by amounts free of the focal
    length. Multiplying `tx, ry` by `f0 / fx` and `ty, rx` by `f0 / fy` makes the network's output
    stand for pixels of image motion, so that a change of the learned focal length moves the image
    only through what the focal length alone explains: the rotation's flow growing as
    `(u - cx)^2 / f` towards the edges. (With metric motions a shorter focal length shrinks every
    sideways flow at once, the cheapest way to lower the loss while depth is poor; docs/findings.md,
    "Learned intrinsics".) At the head's start (`fx = fy = f0`) it is the identity.

    Args:
        motion: `(B, M, 6)` `(tx, ty, tz, rx, ry, rz)`.
        K: `(B, 3, 3)` the learned intrinsics of the same examples.
        f0: the head's start focal length, `start_focal` of the frames' width.
    Returns:
        `(B, M, 6)` float32, carrying the gradient to K.
    """
    check_shape(K, (motion.shape[0], 3, 3), "K")
    x, y = f0 / K[:, 0, 0], f0 / K[:, 1, 1]  # (B,)
    one = torch.ones_like(x)
    scale = torch.stack([x, y, one, y, x, one], dim=-1)  # (B, 6)
    # In float32 whatever the network ran in: a bfloat16 product would quantise the focal
    # length's gradient, which the head's float32 island is there to keep.
    return motion.float() * scale[:, None].float()


def _derivative(image: torch.Tensor, dim: int) -> torch.Tensor:
    """Central differences inside, one-sided at the borders (`torch.gradient`'s, which the ONNX
    exporter does not know)."""
    n = image.shape[dim]
    inside = (image.narrow(dim, 2, n - 2) - image.narrow(dim, 0, n - 2)) / 2
    first = image.narrow(dim, 1, 1) - image.narrow(dim, 0, 1)
    last = image.narrow(dim, n - 1, 1) - image.narrow(dim, n - 2, 1)
    return torch.cat([first, inside, last], dim=dim)


def _brightness_derivatives(
    first: torch.Tensor, second: torch.Tensor, blur: int, pool: int = 1
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`(Ix, Iy, It)`, each `(B, 1, H', W')`, of two RGB frames' grey images, averaged over `pool`
    x `pool` pixels and then box-blurred by `blur` (odd): the spatial derivatives of their mean
    and the difference from `first` to `second`."""
    grey = torch.stack([first.mean(dim=1), second.mean(dim=1)], dim=1)  # (B, 2, H, W)
    if pool > 1:
        grey = F.avg_pool2d(grey, pool, ceil_mode=True)
    if blur > 1:
        grey = F.avg_pool2d(grey, blur, stride=1, padding=blur // 2, count_include_pad=False)
    mean = grey.mean(dim=1, keepdim=True)
    return _derivative(mean, dim=3), _derivative(mean, dim=2), grey[:, 1:] - grey[:, :1]


def normal_flow(first: torch.Tensor, second: torch.Tensor, blur: int) -> torch.Tensor:
    """Per pixel, the image motion from `first` to `second` along the brightness gradient.

    Brightness constancy `Ix u + Iy v + It = 0` determines, at each pixel, only the motion's
    component along the gradient (the aperture problem): `-It (Ix, Iy) / |grad I|^2`, Horn and
    Schunck's normal flow. A camera's rotation moves the whole image alike, so the normal flow
    holds it linearly; a network that must otherwise learn to multiply intensity differences by
    gradients is given the product.

    Args:
        first, second: `(B, 3, H, W)` RGB in `[0, 1]`; blur: box-blur size (odd) applied first.
    Returns:
        `(B, 2, H, W)`: `(u, v)` in pixels, clipped to +-`NORMAL_FLOW_LIMIT`.
    """
    ix, iy, it = _brightness_derivatives(first, second, blur)
    scale = -it / (ix * ix + iy * iy + NORMAL_FLOW_EPS)
    return (torch.cat([ix, iy], dim=1) * scale).clamp(-NORMAL_FLOW_LIMIT, NORMAL_FLOW_LIMIT)


def _solve_spd(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`A^-1 b` for a batch of small symmetric positive definite `A` `(..., n, n)`, `b` `(..., n)`,
    by Gaussian elimination without pivoting (stable for SPD matrices) unrolled over the fixed
    `n`: plain tensor ops, which the ONNX exporter knows (it has no linear solve)."""
    n = A.shape[-1]
    M = torch.cat([A, b.unsqueeze(-1)], dim=-1)  # (..., n, n + 1)
    eye = torch.eye(n, dtype=M.dtype, device=M.device)
    for i in range(n):
        pivot_row = M[..., i, :] / M[..., i, i:i + 1]  # (..., n + 1)
        # Every row j loses M[j, i] times the pivot row; row i itself becomes the pivot row
        # (M[i] - (M[i, i] - 1) pivot_row = pivot_row): one product per step for the ONNX graph.
        M = M - (M[..., :, i] - eye[i]).unsqueeze(-1) * pivot_row.unsqueeze(-2)
    return M[..., n]


def affine_flow(
    first: torch.Tensor, second: torch.Tensor, blur: int, pool: int = 1, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """The affine image motion from `first` to `second` that best explains their difference.

    Brightness constancy `Ix u + Iy v + It = 0` at every pixel, with the motion affine in the
    pixel's position, `u = a0 + a1 x + a2 y`, `v = b0 + b1 x + b2 y`, is one linear equation in
    the six parameters per pixel; their least-squares solution over the whole image (the
    classical direct method; with `AFFINE_RIDGE`) measures a global shift to a small fraction of
    a pixel, where each pixel's normal flow alone is noisy and blind along its edge. A camera's
    small rotation moves the image by such a shift (yaw, pitch) and turn (roll); a forward
    motion adds the divergence `a1 = b2`.

    Args:
        first, second: `(B, 3, H, W)` RGB in `[0, 1]`; blur: box-blur size (odd) applied after
        averaging over `pool` x `pool` pixels (for larger motions: the linearisation holds for
        shifts of a pixel or two of the image fitted); valid: `(B, 1, H, W)`, 1 where `second`
        holds image content (`warp_affine`'s), or None for everywhere: the fit uses only the
        pixels whose pool, blur and derivative see valid pixels alone.
    Returns:
        `(B, 6)`: `(a0, a1, a2, b0, b1, b2)`, the shift in pixels of the input images and its
        change per half image width (x, y are the pixel's offset from the centre divided by half
        the width).
    """
    ix, iy, it = _brightness_derivatives(first, second, blur, pool)
    height, width = it.shape[2:]
    if valid is not None:
        if pool > 1:
            valid = F.avg_pool2d(valid, pool, ceil_mode=True)
        # Eroded by the blur and the central difference: 1 only where every pixel used was valid.
        reach = blur + 2
        keep = -F.max_pool2d(-(valid > 0.999).to(it.dtype), reach, stride=1, padding=reach // 2)
        ix, iy, it = ix * keep, iy * keep, it * keep
    ix, iy, it = ix.flatten(1), iy.flatten(1), it.flatten(1)
    half = width / 2
    x = ((torch.arange(width, dtype=it.dtype, device=it.device) - (width - 1) / 2) / half).expand(height, width)
    y = ((torch.arange(height, dtype=it.dtype, device=it.device) - (height - 1) / 2) / half)[:, None].expand(height, width)
    x, y = x.flatten(), y.flatten()
    J = torch.stack([ix, ix * x, ix * y, iy, iy * x, iy * y], dim=-1)  # (B, HW, 6)
    A = J.transpose(1, 2) @ J  # (B, 6, 6)
    ridge = AFFINE_RIDGE * A.diagonal(dim1=1, dim2=2).mean(dim=1) + 1e-12  # (B,)
    A = A + ridge[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device)
    return pool * _solve_spd(A, -(J * it.unsqueeze(-1)).sum(dim=1))


def warp_affine(image: torch.Tensor, flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`image` sampled at `p + u(p)` for the affine flow `flow` (`affine_flow`'s parameters, in
    pixels of `image`, x and y per half the width from the centre): the second frame warped back
    onto the first when `flow` is their motion. Bilinear, the border's value outside (pixel
    centres at integers, as `grid_sample(align_corners=True)`).

    Returns:
        `(warped, valid)`: `(B, C, H, W)` and `(B, 1, H, W)`, 1 where the sample lies inside.
    """
    height, width = image.shape[-2:]
    half = width / 2
    xs = torch.arange(width, dtype=image.dtype, device=image.device) - (width - 1) / 2
    ys = torch.arange(height, dtype=image.dtype, device=image.device) - (height - 1) / 2
    x, y = (xs / half).expand(height, width), (ys / half)[:, None].expand(height, width)
    a = flow[:, :, None, None]  # (B, 6, 1, 1)
    u = a[:, 0] + a[:, 1] * x + a[:, 2] * y  # (B, H, W)
    v = a[:, 3] + a[:, 4] * x + a[:, 5] * y
    grid = torch.stack([(xs + u) / ((width - 1) / 2), (ys[:, None] + v) / ((height - 1) / 2)], dim=-1)
    valid = (grid.abs() <= 1).all(dim=-1, keepdim=True).permute(0, 3, 1, 2).to(image.dtype)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True), valid


def compose_affine(first: torch.Tensor, then: torch.Tensor, width: int) -> torch.Tensor:
    """The affine flow of `u` followed by `d`: with `W(p) = I(p + u(p))` and `d` the flow from the
    target to `W`, the target's pixel `p` comes from `I` at `p + d(p) + u(p + d(p))`, which is
    affine again: `t = t_u + (1 + M_u / half) t_d`, `M = M_u + (1 + M_u / half) M_d` (translation `t`
    and linear part `M` per half width; `(B, 6)` parameters as `affine_flow`'s)."""
    half = width / 2
    t_u, M_u = first[:, [0, 3]], first[:, [1, 2, 4, 5]].view(-1, 2, 2)
    t_d, M_d = then[:, [0, 3]], then[:, [1, 2, 4, 5]].view(-1, 2, 2)
    lift = torch.eye(2, dtype=first.dtype, device=first.device) + M_u / half  # (B, 2, 2)
    t = t_u + (lift @ t_d.unsqueeze(-1)).squeeze(-1)
    M = M_u + lift @ M_d
    return torch.stack([t[:, 0], M[:, 0, 0], M[:, 0, 1], t[:, 1], M[:, 1, 0], M[:, 1, 1]], dim=1)


def refined_affine_flow(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """`affine_flow` coarse to fine (the classical pyramid of the direct method): at each step of
    `REFINE_LEVELS` the second frame is warped back by the motion measured so far
    (`warp_affine`) and the fit measures what is left, which is composed in (`compose_affine`).
    One linearised fit measures a pixel or two of the image it sees; this measures the whole
    motion of a hand-held turn, many pixels, to a fraction of a pixel.

    Returns:
        `(B, 6)` as `affine_flow`'s, clipped to +-`REFINED_LIMIT`.
    """
    width = first.shape[-1]
    flow = first.new_zeros(first.shape[0], 6)
    for pool, blur in REFINE_LEVELS:
        warped, valid = warp_affine(second, flow)
        step = affine_flow(first, warped, blur, pool, valid)
        flow = compose_affine(flow, step, width).clamp(-REFINED_LIMIT, REFINED_LIMIT)
    return flow


@float32_island
def vehicle_motion(motion: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
    """Motions of a camera on a vehicle that drives along circular arcs.

    A wheeled vehicle moves along the direction it faces (it cannot slide sideways; the
    non-holonomic constraint of Scaramuzza, Fraundorfer and Siegwart, "Real-time monocular visual
    odometry for on-road vehicles with 1-point RANSAC", ICRA 2009). Over one frame its path is
    close to a circular arc, and the chord of an arc bisects the headings at its two ends: a camera
    at the vehicle's centre of rotation that looks where the vehicle drives, along its optical axis
    `z` before the motion and so `R z` after it, moves by `rho (z + R z) / |z + R z|`. So of the
    network's six outputs `(tx, ty, tz, rx, ry, rz)` the rotation is kept, `tz` becomes the
    distance `rho` along the chord, and `tx`, `ty` are not used: the translation's direction comes
    from the rotation, whose image motion is measured far more sharply than a sideways step's
    (docs/findings.md, "Ego-motion on smooth drives").

    The camera is taken to sit at the centre of rotation (for a car, above the rear axle), as
    Scaramuzza et al.'s model. One `l` ahead of it moves by `(R - I) l` more, sideways `l` times
    the turn; that offset is not modelled: the photometric loss does not identify it (learned on
    the demo's drive, whose truth is zero, it grew to several frames' travel behind the camera).

    A car's body also pitches on its suspension (and, less, slips sideways) by a few tenths of a
    degree that change over seconds, not frames: its camera then travels a little above or below
    (beside) where the chord points. `offset` adds that: the direction is
    `(chord + (o_x, o_y, 0)) / |...|`, so for the small angles it is meant for, `o_x` and `o_y`
    turn it right and down by about that many radians.

    Args:
        motion: `(..., 6)` the network's motions `T_k_{k+1}` (docs/conventions.md).
        offset: `(..., 2)` (the shape of `motion` but the last), the direction's offsets
            `(o_x, o_y)` from the chord; None: none.
    Returns:
        `(..., 6)`, the same rotations with the vehicle's translations.
    """
    shape = motion.shape
    vec = motion.reshape(-1, 6)
    R = pose_vec_to_mat(vec)[:, :3, :3]  # (M, 3, 3): the rotation every other user of the motions sees
    z = vec.new_tensor([0.0, 0.0, 1.0])  # the optical axis, where the vehicle drives
    chord = F.normalize(z + R @ z, dim=-1)  # (M, 3)
    if offset is not None:
        chord = F.normalize(chord + F.pad(offset.reshape(-1, 2), (0, 1)), dim=-1)
    return torch.cat([vec[:, 2:3] * chord, vec[:, 3:]], dim=-1).reshape(shape)


def mount_angles_deg(mount: torch.Tensor) -> tuple[float, float]:
    """The direction of travel that a learned mount `(o_x, o_y)` (`PoseNet.mount`) gives a straight
    drive's chord, `(o_x, o_y, 1) / |...|` (`vehicle_motion`), as its angles in degrees off the
    optical axis: to the right (yaw) and down (the image's y), `(atan o_x, atan2(o_y, |(o_x, 1)|))`."""
    o_x, o_y = (float(value) for value in mount.detach().double().cpu())
    return math.degrees(math.atan(o_x)), math.degrees(math.atan2(o_y, math.hypot(o_x, 1.0)))


class PoseNet(nn.Module):
    """Ego-motion network.

    Args:
        num_frames: frames `N` in the stack (>= 2).
        width: channel multiplier for every conv but the prediction (1.0 is the paper's widths).
        norm: normalisation after every conv but the prediction, one of `NORMS` ("batch" is the
            paper's).
        learn_intrinsics: also build an `IntrinsicsHead` on the bottleneck.
        focal_relative_motion: with `learn_intrinsics`, return the motions in units of the learned
            focal length (`focal_relative`).
        intrinsics_head: with `learn_intrinsics`, one of `INTRINSICS_HEADS` (`IntrinsicsHead`'s
            `from_features`).
        square_pixels: with `learn_intrinsics`, learn one focal length for fx and fy.
        motion_features: one of `MOTION_FEATURES` ("stack" is the paper's).
        motion_model: one of `MOTION_MODELS` ("free" is the paper's).
        constant_speed: with "vehicle", every neighbour pair of a stack moves the distance of
            the mean of the network's per-pair distances `tz` (the vehicle keeps its speed within
            the snippet); each pair keeps its own rotation.
        travel_offset: with "vehicle", one of `TRAVEL_OFFSETS`: "vertical", the network's `ty`
            averaged over the stack's pairs (the body's attitude changes slowly), as the vertical
            `offset` of `vehicle_motion` for every pair; "none": the chord.
        learn_mount: with "vehicle", a learned `(o_x, o_y)` (started at zero) added to every
            pair's offset: one direction of travel off the chord for all the data, the camera's
            mount on its car.
        mount_axes: with `learn_mount`, one of `MOUNT_AXES`: "both" learns `(o_x, o_y)`,
            "vertical" `o_y` alone (`o_x` stays zero: it gets no gradient).
    """

    def __init__(
        self,
        num_frames: int = 3,
        width: float = 1.0,
        norm: str = "batch",
        learn_intrinsics: bool = False,
        motion_features: str = "stack",
        focal_relative_motion: bool = False,
        intrinsics_head: str = "features",
        square_pixels: bool = False,
        motion_model: str = "free",
        constant_speed: bool = False,
        travel_offset: str = "none",
        learn_mount: bool = False,
        mount_axes: str = "both",
    ) -> None:
        super().__init__()
        if num_frames < 2:
            raise ValueError(f"PoseNet needs at least 2 frames, got num_frames={num_frames}")
        if norm not in NORMS:
            raise ValueError(f"PoseNet norm must be one of {NORMS}, got {norm!r}")
        if motion_features not in MOTION_FEATURES:
            raise ValueError(f"PoseNet motion_features must be one of {MOTION_FEATURES}, got {motion_features!r}")
        if focal_relative_motion and not learn_intrinsics:
            raise ValueError("PoseNet focal_relative_motion needs learn_intrinsics")
        if intrinsics_head not in INTRINSICS_HEADS:
            raise ValueError(f"PoseNet intrinsics_head must be one of {INTRINSICS_HEADS}, got {intrinsics_head!r}")
        if motion_model not in MOTION_MODELS:
            raise ValueError(f"PoseNet motion_model must be one of {MOTION_MODELS}, got {motion_model!r}")
        if constant_speed and motion_model != "vehicle":
            raise ValueError("PoseNet constant_speed needs motion_model='vehicle'")
        if travel_offset not in TRAVEL_OFFSETS:
            raise ValueError(f"PoseNet travel_offset must be one of {TRAVEL_OFFSETS}, got {travel_offset!r}")
        if travel_offset != "none" and motion_model != "vehicle":
            raise ValueError("PoseNet travel_offset needs motion_model='vehicle'")
        if learn_mount and motion_model != "vehicle":
            raise ValueError("PoseNet learn_mount needs motion_model='vehicle'")
        if mount_axes not in MOUNT_AXES:
            raise ValueError(f"PoseNet mount_axes must be one of {MOUNT_AXES}, got {mount_axes!r}")
        self.motion_model = motion_model
        self.constant_speed = constant_speed
        self.travel_offset = travel_offset
        # The mount: the direction of travel's offsets (o_x, o_y) from the chord, in radians for
        # small angles, so that Adam moves it by about its learning rate a step.
        self.mount = nn.Parameter(torch.zeros(2)) if learn_mount else None
        self.mount_axes = mount_axes
        self.focal_relative_motion = focal_relative_motion
        self.num_frames = num_frames
        self.motion_features = motion_features
        layers = []
        in_ch = 3 * num_frames
        if motion_features in AFFINE_INPUTS:
            in_ch += 2 * len(NORMAL_FLOW_BLURS) * (num_frames - 1)
        for channels, kernel in zip(CHANNELS, KERNELS):
            out_ch = scaled_channels(channels, width)
            layers.append(conv_bn_relu(in_ch, out_ch, kernel, 2, norm))
            in_ch = out_ch
        self.convs = nn.Sequential(*layers)
        self.pred = nn.Conv2d(in_ch, POSE_VEC_SIZE * (num_frames - 1), 1)
        init_weights(self)
        self.affine_pred = None
        if motion_features in AFFINE_INPUTS:
            # Rotation only: a small rotation moves the whole image by the same affine flow at any
            # depth, while a translation's image motion scales with inverse depth, which one
            # global fit cannot know (it would read a turn as a sideways step as readily).
            self.affine_levels = len(AFFINE_LEVELS) + (motion_features == "refined_affine_flow")
            self.affine_pred = nn.Linear(6 * self.affine_levels * (num_frames - 1), 3 * (num_frames - 1))
            nn.init.zeros_(self.affine_pred.weight)
            nn.init.zeros_(self.affine_pred.bias)
        # Built after the initialisation, which it leaves alone (and which then draws the same
        # random numbers as without it).
        self.intrinsics = (
            IntrinsicsHead(in_ch, intrinsics_head == "features", square_pixels) if learn_intrinsics else None
        )

    def forward(
        self, stack: torch.Tensor, with_intrinsics: bool = False, extra: torch.Tensor | None = None
    ) -> torch.Tensor | tuple[torch.Tensor, ...]:
        """Motion between each pair of neighbouring frames (and the camera's intrinsics).

        Args:
            stack: `(B, 3N, H, W)`, the N RGB frames in `[0, 1]` concatenated on channels in
                sequence order.
            with_intrinsics: also return the `IntrinsicsHead`'s prediction (a keyword of
                `forward`, so that DistributedDataParallel sees the head's gradients).
            extra: `(B', 3N, H', W')`, more stacks of any size whose motions to return as well
                (the rotation-consistency loss's; one call, so that DistributedDataParallel sees
                one forward per step).
        Returns:
            `(B, N - 1, 6)`; vector `k` is `(tx, ty, tz, rx, ry, rz)` of `T_k_{k+1}`, which maps
            points of frame `k + 1` into frame `k` (docs/conventions.md); with
            `focal_relative_motion` already through `focal_relative`. With `with_intrinsics`,
            `(motion, K)` with K `(B, 3, 3)` of the `H x W` frames. With `extra`, its motions
            `(B', N - 1, 6)` come last, never through `focal_relative` (the rotation-consistency
            loss reads them with the camera its turns were made with).
        """
        dims = check_shape(stack, ("B", 3 * self.num_frames, "H", "W"), "frame stack")
        if with_intrinsics and self.intrinsics is None:
            raise ValueError("this PoseNet was built without learn_intrinsics, so it predicts no intrinsics")
        features = self._features(stack)
        motion = self._motion(features, stack)
        K = self.intrinsics(features, dims["H"], dims["W"]) if with_intrinsics or self.focal_relative_motion else None
        if self.focal_relative_motion:
            motion = focal_relative(motion, K, start_focal(dims["W"]))
        outputs = (motion, K) if with_intrinsics else (motion,)
        if extra is not None:
            check_shape(extra, ("B'", 3 * self.num_frames, "H'", "W'"), "extra frame stack")
            outputs += (self._motion(self._features(extra), extra),)
        return outputs[0] if len(outputs) == 1 else outputs

    def _features(self, stack: torch.Tensor) -> torch.Tensor:
        """The bottleneck `(B, C, h, w)` of a `(B, 3N, H, W)` stack."""
        images = normalize_image(stack)
        if self.motion_features in AFFINE_INPUTS:
            # The float32 island returns float32; the convs take the stack's dtype (bfloat16
            # weights in bf16 inference).
            return self.convs(torch.cat([images, self._normal_flows(stack).to(images.dtype)], dim=1))
        return self.convs(images)

    @float32_island
    def _normal_flows(self, stack: torch.Tensor) -> torch.Tensor:
        """`(B, 2 len(NORMAL_FLOW_BLURS) (N - 1), H, W)`: every neighbour pair's normal flows,
        divided by `NORMAL_FLOW_LIMIT` to lie in [-1, 1] as the images do."""
        frames = stack.float().split(3, dim=1)
        flows = [
            normal_flow(frames[k], frames[k + 1], blur) for k in range(self.num_frames - 1) for blur in NORMAL_FLOW_BLURS
        ]
        return torch.cat(flows, dim=1) / NORMAL_FLOW_LIMIT

    @float32_island
    def _affine_flows(self, stack: torch.Tensor) -> torch.Tensor:
        """`(B, 6 L (N - 1))`: every neighbour pair's affine flows (`affine_flow`, pixels) at each
        of the `L` levels, clipped to +-`NORMAL_FLOW_LIMIT` pixels of the level's pooled image:
        `AFFINE_LEVELS`, and with "refined_affine_flow" last `refined_affine_flow`'s."""
        frames = stack.float().split(3, dim=1)
        # Every neighbour pair at once, along the batch: (N - 1) B pairs, pair-major.
        firsts, seconds = torch.cat(frames[:-1], dim=0), torch.cat(frames[1:], dim=0)
        levels = [
            affine_flow(firsts, seconds, blur, pool).clamp(-NORMAL_FLOW_LIMIT * pool, NORMAL_FLOW_LIMIT * pool)
            for pool, blur in AFFINE_LEVELS
        ]
        if self.motion_features == "refined_affine_flow":
            levels.append(refined_affine_flow(firsts, seconds))
        flows = torch.stack(levels, dim=1).view(self.num_frames - 1, -1, self.affine_levels * 6)  # (N - 1, B, 6 L)
        return flows.transpose(0, 1).reshape(-1, (self.num_frames - 1) * self.affine_levels * 6)

    def _motion(self, features: torch.Tensor, stack: torch.Tensor) -> torch.Tensor:
        pred = OUTPUT_SCALE * self.pred(features).mean(dim=(2, 3)).view(-1, self.num_frames - 1, POSE_VEC_SIZE)
        if self.affine_pred is not None:
            rotation = AFFINE_OUTPUT_SCALE * self.affine_pred(self._affine_flows(stack).to(pred.dtype))
            pred = torch.cat([pred[..., :3], pred[..., 3:] + rotation.view(-1, self.num_frames - 1, 3)], dim=-1)
        if self.motion_model == "vehicle":
            if self.constant_speed:
                speed = pred[..., 2:3].mean(dim=-2, keepdim=True).expand_as(pred[..., 2:3])
                pred = torch.cat([pred[..., :2], speed, pred[..., 3:]], dim=-1)
            offset = None
            if self.travel_offset == "vertical":
                mean = pred[..., :2].mean(dim=-2, keepdim=True).expand_as(pred[..., :2])  # the snippet's (tx, ty)
                offset = torch.cat([torch.zeros_like(mean[..., :1]), mean[..., 1:]], dim=-1)  # (0, ty)
            if self.mount is not None:
                mount = self.mount.to(pred.dtype)
                if self.mount_axes == "vertical":
                    mount = torch.cat([torch.zeros_like(mount[:1]), mount[1:]])
                mount = mount.expand_as(pred[..., :2])
                offset = mount if offset is None else offset + mount
            return vehicle_motion(pred, offset)
        return pred
