"""The one typed configuration tree: data, model, loss, train.

Each group is a frozen dataclass with a docstring per field and validation in `__post_init__`;
the whole tree is validated once when built and saved into every checkpoint.
"""

from __future__ import annotations

import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import yaml

ICP_METRICS = ("point_to_plane", "point_to_point")
ICP_CORRESPONDENCES = ("projective", "nearest")
POSE_NORMS = ("batch", "group", "none")
POSE_INPUTS = ("stack", "correlation", "normal_flow", "affine_flow", "refined_affine_flow")
"""`model.pose_input` choices (the same as `vid2depth.models.pose_net.MOTION_FEATURES`, which a test
keeps equal: the config does not import the models)."""
MOTION_MODELS = ("free", "vehicle")
"""`model.motion_model` choices (the same as `vid2depth.models.pose_net.MOTION_MODELS`)."""
TRAVEL_OFFSETS = ("none", "vertical", "both")
"""`model.travel_offset` choices (the same as `vid2depth.models.pose_net.TRAVEL_OFFSETS`)."""
INTRINSICS_HEADS = ("features", "global")
"""`model.intrinsics_head` choices (the same as `vid2depth.models.pose_net.INTRINSICS_HEADS`)."""
GORDON_INTRINSICS = (
    "model.learn_intrinsics=true",
    "model.intrinsics_head=features",
    "model.focal_relative_motion=false",
    "model.square_pixels=false",
)
"""Overrides that learn the intrinsics as Gordon et al. ("Depth from Videos in the Wild", ICCV
2019) published: the camera from the ego-motion bottleneck, fx and fy apart, metric motions."""
HAND_HELD = (
    "model.pose_input=refined_affine_flow",
    "loss.rotation_consistency_weight=1.0",
    "loss.refine_motion=3",
)
"""Overrides for a hand-held video, whose camera turns more between frames than its parallax moves
the image (`vid2depth train --hand-held`; docs/handheld.md §7-9): an ego-motion network that reads
the image's affine motion coarse to fine, the rotation-consistency loss that teaches it to measure
turns, and the turn of every predicted motion refined by photometric alignment before the losses
see it. None of the three is in the paper."""
VEHICLE = (
    "model.motion_model=vehicle",
    "model.pose_input=affine_flow",
    "model.constant_speed=true",
    "model.travel_offset=vertical",
    "loss.rotation_consistency_weight=1.0",
    "train.ema_decay=0.99",
)
"""Overrides for a camera on a car (`vid2depth train --vehicle`, the demo's default; docs/ego_motion.md
§13-15): the translation moves along the arc the rotation implies (a car cannot slide sideways),
tilted up or down by the body's pitch on its suspension, at one speed through each snippet; the
rotation is measured from the image's affine motion, which the rotation-consistency loss teaches
the network to read; and validation and checkpoints use a moving average of the weights. None of
them is in the paper."""
LEARNED_CAMERA_FIELDS = ("intrinsics_head", "focal_relative_motion", "square_pixels")
"""Fields of the model group that act only with `model.learn_intrinsics`."""
CROPS = ("random", "principal_point")
UNKNOWN_CAMERA_HFOV_DEG = 60.0
"""The horizontal field of view assumed for a camera nobody knows: the nominal intrinsics of
`prepare video --unknown-intrinsics` and the start of the learned intrinsics
(`model.learn_intrinsics`). A plausible middle between the paper's phone (50.9) and KITTI (81)."""


@dataclass(frozen=True)
class ModelConfig:
    num_frames: int = 3
    """Frames per training example (the ego-motion network sees all of them stacked)."""
    width: float = 1.0
    """Channel-width multiplier of the depth network; 1.0 is the paper's widths."""
    pose_width: float = 1.0
    """Channel-width multiplier of the ego-motion network, separate from `width` because at full
    width it costs under 1% of a step; 1.0 is the paper's widths."""
    batch_norm: bool = True
    """Batch norm after every conv but the output layers of the depth network, as the paper;
    off gives convs biases."""
    pose_norm: str = "batch"
    """Normalisation in the ego-motion network: "batch" (the paper's), "none" (convs with biases,
    as SfMLearner's pose network) or "group" (per example). On the demo "none" gives a better
    ATE and a worse depth at equal steps (docs/ego_motion.md)."""
    pose_input: str = "stack"
    """What the ego-motion network sees (`vid2depth.models.pose_net.MOTION_FEATURES`): "stack",
    the frames on channels (the paper's); "normal_flow", the stack and, per neighbour pair, the
    normal flow of its grey images at three blurs; "correlation", the stack and a local
    correlation volume of learned features after the first conv; "affine_flow", "normal_flow"'s
    input and each pair's least-squares affine image motion, mapped to the rotation by a linear
    layer of its own; "refined_affine_flow", "affine_flow" with one more level, the affine motion
    fitted coarse to fine (`vid2depth.models.pose_net.refined_affine_flow`), which measures motions
    of many pixels (a hand-held ride's turns)."""
    motion_model: str = "free"
    """How the ego-motion network's outputs become a motion (`vid2depth.models.pose_net.MOTION_MODELS`):
    "free", six independent components (the paper's); "vehicle", for a camera on a car or any
    wheeled vehicle: the translation moves along the arc its rotation implies (it cannot slide
    sideways; `vid2depth.models.pose_net.vehicle_motion`), the camera looking where the vehicle
    drives (`learn_mounting`). Not for hand-held or flying cameras."""
    learn_mounting: bool = False
    """With `motion_model=vehicle`: learn the direction the vehicle drives in camera coordinates
    (two angles, started straight ahead) instead of taking it along the optical axis. On the demo's
    drive, whose camera looks exactly ahead, the learned direction settled 0.45-0.9 degrees to the
    left and the ATE followed it (docs/ego_motion.md §13): turn it on only for a camera mounted visibly
    askew."""
    constant_speed: bool = False
    """With `motion_model=vehicle`: the vehicle keeps its speed within a snippet, so every
    neighbour pair of a stack moves the same distance along its arc, the mean of the network's
    per-pair distances (`vid2depth.models.pose_net.PoseNet`). Through a depth map still 20 % off,
    the frames barely determine the ratio of two successive steps (on the demo's drive 8 % of a
    step moves the median pixel by a third of a pixel), and the network's per-pair distances drift
    apart by 1-8 % from one checkpoint to the next, which the ATE charges in full
    (docs/ego_motion.md §14). A car's speed changes by a per cent or two over a 10 Hz snippet.
    Off: a distance per pair."""
    travel_offset: str = "none"
    """With `motion_model=vehicle`: "vertical", the direction of travel may point a little above or
    below the chord its rotation implies, by the network's `ty` averaged over the snippet (a car's
    body pitches on its suspension by tenths of a degree for seconds at a time; on the demo's test
    drive the camera travels 0.33 degrees off the chord, which cost more than the rest of the
    model's error, docs/ego_motion.md §15); "both", sideways too (`tx`, a slip); "none", the chord
    (`vid2depth.models.pose_net.vehicle_motion`)."""
    learn_intrinsics: bool = False
    """Learn the camera's intrinsics with the networks (after Gordon et al., "Depth from Videos in
    the Wild", ICCV 2019): the ego-motion network's `IntrinsicsHead` gives fx, fy, cx, cy (as
    `intrinsics_head`, `square_pixels` and `focal_relative_motion` below say), and their batch
    average replaces the data's intrinsics in the warp and the 3D loss. Off is the paper's: the
    data's intrinsics. Needed for data prepared with `--unknown-intrinsics`."""
    focal_relative_motion: bool = True
    """With `learn_intrinsics` (ignored without): the ego-motion network's sideways translations and
    pitch/yaw are read in units of the learned focal length (times `f0 / fx` or `f0 / fy`, `f0` the
    head's start), so that they move the image by the same pixels whatever the focal length, and the
    focal length is learned from what only it explains (the rotation's flow growing towards the
    edges), not as the cheapest knob that shrinks every flow. False: the motions are metric whatever
    K, as Gordon et al."""
    intrinsics_head: str = "global"
    """With `learn_intrinsics` (ignored without): "global", one learned camera for all the training
    data, which the bottleneck's changing features do not move, or "features", the camera predicted
    from the ego-motion tower's bottleneck, as Gordon et al. (`vid2depth.models.pose_net.IntrinsicsHead`)."""
    square_pixels: bool = True
    """With `learn_intrinsics` (ignored without): learn one focal length for fx and fy (square
    pixels, as nearly every camera has). False: two, as Gordon et al.

    These three defaults are this project's way of learning the camera, measured better than Gordon
    et al.'s as published (README, "Learned intrinsics"); `GORDON_INTRINSICS` sets theirs."""

    @property
    def motion_is_focal_relative(self) -> bool:
        """Whether the ego-motion network's motions are focal-relative (`focal_relative_motion`
        with learned intrinsics)."""
        return self.learn_intrinsics and self.focal_relative_motion

    def __post_init__(self) -> None:
        if self.num_frames < 2:
            raise ValueError(f"model.num_frames must be >= 2, got {self.num_frames}")
        for name in ("width", "pose_width"):
            if not getattr(self, name) > 0:
                raise ValueError(f"model.{name} must be > 0, got {getattr(self, name)}")
        if self.pose_norm not in POSE_NORMS:
            raise ValueError(f"model.pose_norm must be one of {POSE_NORMS}, got {self.pose_norm!r}")
        if self.pose_input not in POSE_INPUTS:
            raise ValueError(f"model.pose_input must be one of {POSE_INPUTS}, got {self.pose_input!r}")
        if self.intrinsics_head not in INTRINSICS_HEADS:
            raise ValueError(f"model.intrinsics_head must be one of {INTRINSICS_HEADS}, got {self.intrinsics_head!r}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"model.motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}")
        if self.learn_mounting and self.motion_model != "vehicle":
            raise ValueError("model.learn_mounting needs model.motion_model=vehicle")
        if self.constant_speed and self.motion_model != "vehicle":
            raise ValueError("model.constant_speed needs model.motion_model=vehicle")
        if self.travel_offset not in TRAVEL_OFFSETS:
            raise ValueError(f"model.travel_offset must be one of {TRAVEL_OFFSETS}, got {self.travel_offset!r}")
        if self.travel_offset != "none" and self.motion_model != "vehicle":
            raise ValueError("model.travel_offset needs model.motion_model=vehicle")


@dataclass(frozen=True)
class LossConfig:
    num_scales: int = 4
    """Scales of the loss pyramid, from the input resolution down by factors of 2."""
    reconstruction_weight: float = 0.85
    """alpha: masked L1 photometric reconstruction."""
    ssim_weight: float = 0.15
    """omega: (1 - SSIM) / 2 structural dissimilarity."""
    smoothness_weight: float = 0.05
    """gamma: edge-aware disparity smoothness (also scaled by 1 / 2^s per scale)."""
    icp_weight: float = 0.1
    """beta: the 3D point-cloud alignment loss (also scaled by 1 / 2^s per scale); 0 turns it off."""
    use_ssim: bool = True
    """Include the SSIM term (the paper's "no SSIM" ablation turns it off)."""
    normalize_smoothness: bool = False
    """Divide disparity by its mean before the smoothness term (monodepth2); off is the release."""
    use_principled_masks: bool = True
    """Weight photometric terms by the analytic validity masks (off: every pixel counts)."""
    icp_metric: str = "point_to_plane"
    """ICP error metric: "point_to_plane" (the paper's text) or "point_to_point" (the release)."""
    icp_correspondence: str = "projective"
    """ICP correspondences: "projective" data association or exact "nearest" neighbour."""
    icp_iterations: int = 3
    """ICP iterations (it may stop early once converged). The release's PCL ICP ran up to 10; on
    the network's noisy clouds ICP never converges early, so its cost grows with every iteration,
    and 3 learned as well as 10 at equal steps on the demo (docs/ego_motion.md)."""
    icp_first_scale: int = 0
    """The 3D loss runs at scales `icp_first_scale .. num_scales - 1` only (0: at every scale, as
    the paper). The finest scale holds four times the points of the next and most of ICP's time:
    on the demo 1 made the 3D loss cost 7-12 % more time per step instead of 27-32 % (three runs
    in two seeds and two recipes, docs/ego_motion.md sections 14-15)."""
    min_reprojection: bool = False
    """Per pixel, take the error of the target frame's best source frame, not the sum over its
    sources (monodepth2, Godard et al. ICCV 2019, "per-pixel minimum reprojection loss"): the
    error is `reconstruction_weight * L1 + ssim_weight * SSIM` per pixel (monodepth2 mixes 0.15
    L1 + 0.85 SSIM: set the two weights so for its exact mix). Off is the paper's loss."""
    automask: bool = False
    """Count a pixel only where the warped source explains the target better than the unwarped
    source does (monodepth2's auto-masking, with its 1e-5 Gaussian tie-break noise on the
    identity error): drops objects that move with the camera and frames where it stands still.
    Off is the paper's loss."""
    rotation_consistency_weight: float = 0.0
    """Weight of the rotation-consistency loss (`vid2depth.losses.rotation`, not in the paper):
    every training snippet is also shown to the ego-motion network with each frame's camera
    turned by a random rotation, and its prediction must match the original's composed with
    those rotations. Teaches the network to measure rotation from the frames. 0 (the paper's)
    leaves it out."""
    rotation_consistency_angle: float = 0.01
    """Largest angle, radians, about each axis of each frame's random turn for the
    rotation-consistency loss (0.01 rad moves a 416-pixel-wide frame's centre by ~3 pixels at a
    60-degree field of view)."""
    refine_motion: int = 0
    """Gauss-Newton steps per level of direct photometric alignment (`vid2depth.geometry.align`, at
    its two coarse levels, `REFINE_LEVELS`) that refine the rotation of each predicted motion
    `T_k_{k+1}`, its translation held, through the current depth of frame k+1 before the losses see
    it (not in the paper). The losses then warp with the refined turn, so depth learns with it; the
    ego-motion network gets their gradient at it (straight through) and is pulled towards it by
    `refine_motion_weight`. A turn moves the image whatever the depth, so the alignment measures
    it even through a poor depth map (on the synthetic bike ride 0.34 degrees of error a frame
    pair against the network's 0.60, `scripts/pose_floor.py`). The translation is held because a
    motion refined in all six components explains the frames through any depth, and depth then
    learns nothing (the ride's depth went flat; docs/handheld.md §8 has both). 0 (the paper's)
    leaves it out."""
    refine_motion_weight: float = 1.0
    """With `refine_motion`: weight of the mean L1 distance between the network's motions and the
    refined ones, in units of the network's output scale (as the rotation-consistency loss)."""
    icp_mask_moving: bool = False
    """Leave out of ICP's correspondences the target-frame points that the auto-mask drops (a
    rigid alignment cannot explain what moves; the mask is computed for this even where
    `automask` is off). Off is the paper's 3D loss."""
    automask_full_resolution: bool = False
    """Compute the auto-mask once, at the finest scale, and weight every coarser scale by its area
    average, instead of comparing each scale's own downsampled images. monodepth2 scores every
    scale at the input resolution (upsampled disparities), so its mask sees full-resolution motion;
    at scale s the motion is 2^-s pixels per pixel, and the unwarped source beats even the exact
    warp on more static pixels (the demo's moving street at its true depth and motion: 24 % of
    static pixels at scale 0, 29, 38 and 46 % at scales 1-3; its lead cars 95-96 % at each;
    `scripts/automask_diagnosis.py`)."""
    automask_stationary: float = 0.0
    """With `automask` or `icp_mask_moving`: also drop every pixel whose identity error (the
    unwarped source against the target, with `min_reprojection` the minimum over its sources) is
    below this fraction of the image's median identity error: pixels that do not change between
    frames whatever the depth, such as a car driving ahead at the camera's speed. Not in
    monodepth2 (whose mask compares against the current warp, so a car whose depth has run to
    infinity warps like no motion and the mask keeps half of it, pulling it further out); this rule
    does not depend on the prediction. 0 (off) is monodepth2's auto-mask. At 0.2, on the demo's
    moving street this drops 73, 73, 70 and 54 % of the lead cars' pixels at scales 0-3, and 21-13 %
    of the static ones, texture-less or far pixels whose error hardly depends on depth
    (`scripts/automask_diagnosis.py`)."""
    automask_margin: float = 0.0
    """With `automask` or `icp_mask_moving`: a pixel counts only where the warp's error is below
    `(1 - margin)` times the identity error, not merely below it. Not in monodepth2: there a pixel
    whose warp is no better than no motion is a coin toss (the tie-break noise) and the half it
    keeps is pulled towards the warp that equals no motion, infinite depth, so a car driving with
    the camera drifts out once its depth is large. With a margin such pixels are dropped whatever
    their depth. 0 (off) is monodepth2's rule. At 0.1, on the demo's moving street at its true depth
    and motion, the mask drops 28 % of static pixels instead of 24 % (scale 0; 53 % instead of 46 %
    at scale 3: `scripts/automask_diagnosis.py`)."""

    def __post_init__(self) -> None:
        if not 1 <= self.num_scales <= 6:
            raise ValueError(f"loss.num_scales must be in [1, 6], got {self.num_scales}")
        if not 0 < self.rotation_consistency_angle <= 0.1:
            raise ValueError(f"loss.rotation_consistency_angle must be in (0, 0.1] radians, got {self.rotation_consistency_angle}")
        if self.refine_motion < 0:
            raise ValueError(f"loss.refine_motion must be >= 0 (Gauss-Newton steps per level), got {self.refine_motion}")
        for name in ("reconstruction_weight", "ssim_weight", "smoothness_weight", "icp_weight", "rotation_consistency_weight",
                     "refine_motion_weight"):
            value = getattr(self, name)
            if not value >= 0:
                raise ValueError(f"loss.{name} must be >= 0, got {value}")
        if self.icp_metric not in ICP_METRICS:
            raise ValueError(f"loss.icp_metric must be one of {ICP_METRICS}, got {self.icp_metric!r}")
        if self.icp_correspondence not in ICP_CORRESPONDENCES:
            raise ValueError(
                f"loss.icp_correspondence must be one of {ICP_CORRESPONDENCES}, "
                f"got {self.icp_correspondence!r}"
            )
        if self.icp_iterations < 1:
            raise ValueError(f"loss.icp_iterations must be >= 1, got {self.icp_iterations}")
        if not 0 <= self.icp_first_scale < self.num_scales:
            raise ValueError(
                f"loss.icp_first_scale must be in [0, loss.num_scales - 1 = {self.num_scales - 1}], "
                f"got {self.icp_first_scale}"
            )
        if not 0 <= self.automask_stationary < 1:
            raise ValueError(f"loss.automask_stationary must be in [0, 1), got {self.automask_stationary}")
        if not 0 <= self.automask_margin < 1:
            raise ValueError(f"loss.automask_margin must be in [0, 1), got {self.automask_margin}")
        for name in ("automask_stationary", "automask_margin"):
            if getattr(self, name) and not (self.automask or self.icp_mask_moving):
                raise ValueError(f"loss.{name} needs loss.automask or loss.icp_mask_moving")

    @property
    def use_icp(self) -> bool:
        return self.icp_weight > 0

    def without_automask(self) -> LossConfig:
        """This loss with the auto-mask off, for the photometric terms and for ICP, and so its
        variants that need it (`train.automask_warmup_steps`)."""
        return replace(self, automask=False, icp_mask_moving=False, automask_margin=0.0, automask_stationary=0.0)


@dataclass(frozen=True)
class DataConfig:
    roots: tuple[str, ...] = ()
    """Folders of the prepared training format (train.txt, val.txt, examples), set by `--data`
    (repeatable): training reads their concatenation, each example with its own intrinsics, and
    validation reports each folder's val split. Old configs' single `root` is read as one folder."""
    weights: tuple[float, ...] = ()
    """Sampling weight of each folder in `roots`: an epoch (as many examples as all the folders
    hold) draws the share `weights[f] / sum(weights)` of them from folder `f`, so a small folder's
    examples repeat. Empty: every example once per epoch."""
    height: int = 128
    """Height of one frame in pixels; stored images must have exactly this height."""
    width: int = 416
    """Width of one frame in pixels; stored images must be `num_frames * width` wide."""
    num_frames: int = 3
    """Frames per example; must equal `model.num_frames`."""
    train_split: str = "train"
    """Split list used for training (`ROOT/<train_split>.txt`)."""
    val_split: str = "val"
    """Split list used for validation each epoch (`ROOT/<val_split>.txt`)."""
    augment: bool = True
    """Apply the release's augmentations to training examples (never to validation)."""
    gamma_range: tuple[float, float] = (0.8, 1.2)
    """Random gamma `image ** g`, g uniform in this range."""
    brightness_range: tuple[float, float] = (0.5, 2.0)
    """Random brightness factor, uniform in this range."""
    color_range: tuple[float, float] = (0.8, 1.2)
    """Random per-channel colour factor, each of R, G, B uniform in this range."""
    scale_range: tuple[float, float] = (1.0, 1.15)
    """Random zoom per axis, uniform in this range, then a random crop back to height x width."""
    crop: str = "random"
    """Where the crop after the zoom lies: "random" (the release's) or "principal_point", the
    offset that keeps the principal point where it was (to half a pixel). A random crop moves the
    principal point by up to 7.5% of the frame, and with it the focus of expansion of a forward
    motion; the ego-motion network never sees the intrinsics, so it cannot tell that shift from a
    sideways motion of the camera (docs/ego_motion.md §8)."""
    flip: bool = False
    """Mirror each training example left to right with probability 1/2, its principal point with
    it (monodepth2's augmentation; the paper's release had none)."""
    rotation_deg: float = 0.0
    """Turn each frame's camera by its own random rotation, each of (rx, ry, rz) uniform in
    +-this many degrees, by warping the frame with `K R K^-1` (exact for a rotation); 0: off."""
    num_workers: int = 2
    """DataLoader worker processes (0 reads in the training process)."""

    def __post_init__(self) -> None:
        if any(not root for root in self.roots):
            raise ValueError(f"data.roots must hold non-empty folder names, got {list(self.roots)}")
        if len(set(self.roots)) != len(self.roots):
            raise ValueError(f"data.roots names a folder twice: {list(self.roots)} (use data.weights to weight one)")
        if self.weights:
            if len(self.weights) != len(self.roots):
                raise ValueError(
                    f"data.weights needs one weight per folder of data.roots ({len(self.roots)}), got {list(self.weights)}"
                )
            if not all(w >= 0 and math.isfinite(w) for w in self.weights) or not sum(self.weights) > 0:
                raise ValueError(f"data.weights must be finite, >= 0 and not all 0, got {list(self.weights)}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"data.height and data.width must be >= 1, got {self.height}x{self.width}")
        if self.num_frames < 2:
            raise ValueError(f"data.num_frames must be >= 2, got {self.num_frames}")
        if not self.train_split or not self.val_split:
            raise ValueError("data.train_split and data.val_split must be non-empty")
        for name in ("gamma_range", "brightness_range", "color_range", "scale_range"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"data.{name} must be (low, high) with 0 < low <= high, got {(low, high)}")
        if self.crop not in CROPS:
            raise ValueError(f"data.crop must be one of {CROPS}, got {self.crop!r}")
        if not (0 <= self.rotation_deg <= 10):
            raise ValueError(f"data.rotation_deg must be in [0, 10] degrees, got {self.rotation_deg}")
        if self.scale_range[0] < 1:
            raise ValueError(
                f"data.scale_range must start at >= 1 so that the zoomed image covers the crop, "
                f"got {self.scale_range}"
            )
        if self.num_workers < 0:
            raise ValueError(f"data.num_workers must be >= 0, got {self.num_workers}")


DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16")
"""`train.precision` and every command's `--precision` (the policy is `vid2depth.precision`)."""
LEGACY_MIXED_PRECISION = {"no": "fp32", "bf16": "bf16"}
"""`train.mixed_precision` of older configs and checkpoints -> `train.precision`."""
SELECT_BY = ("auto", "abs_rel", "photometric", "loss")


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 2e-4
    """Adam learning rate (the release's 0.0002)."""
    beta1: float = 0.9
    """Adam beta1."""
    beta2: float = 0.999
    """Adam beta2 (the TF and torch default; the release did not set it)."""
    weight_decay: float = 0.0
    """L2 penalty added by Adam. 0 by default because the release, although it attached a 0.05 L2
    regularizer to its conv layers, never added the regularization losses to the total loss it
    optimized, so its effective weight decay was zero."""
    batch_size: int = 4
    """Examples per step, in all: under torchrun each of the W processes takes batch_size / W of
    them, so a run trains the same way whatever the number of processes."""
    epochs: int = 20
    """Passes over the training split (the paper trains about 20)."""
    max_steps: int | None = None
    """Stop after this many optimizer steps in total (None: run all epochs)."""
    time_budget_s: float | None = None
    """Stop, validate and checkpoint once one call of `train` has run this many seconds (it
    always takes at least one step)."""
    seed: int = 0
    """Seeds weight initialization, the data order and the augmentations."""
    init_from: str = ""
    """Checkpoint whose weights start this run (`--init-from`; fine-tuning): both networks are
    loaded from it, the optimizer and the step start afresh. Empty: random initialization."""
    device: str = "auto"
    """"auto" (CUDA when available, else CPU), "cpu", "cuda" or "cuda:N"."""
    deterministic: bool = False
    """Deterministic kernels, so that a resumed run matches an uninterrupted one bit for bit.
    CPU only: a run that would train on CUDA is refused (PyTorch has no deterministic CUDA
    backward for grid_sample and bilinear upsampling)."""
    grad_clip_norm: float | None = None
    """Clip the global gradient norm to this value (None: no clipping, as in the release)."""
    log_every: int = 10
    """Write scalar losses to TensorBoard and train_log.jsonl every this many steps."""
    image_log_every: int = 500
    """Write depth, warped-frame and mask images to TensorBoard every this many steps (0: never)."""
    checkpoint_every: int = 1000
    """Also write `last.pt` every this many steps (one is always written after each epoch)."""
    keep_step_checkpoints: bool = False
    """Also keep a copy of each periodic checkpoint as `step_XXXXXXX.pt`."""
    max_nonfinite_steps: int = 5
    """Stop when this many steps in a row had a non-finite loss or gradient (each one is skipped)."""
    precision: str = "auto"
    """"auto" (bf16 where the device runs bfloat16 natively: CUDA compute capability >= 8.0, CPUs
    with AMX-BF16 or AVX512-BF16; else fp32), "fp32", or "bf16": both networks under bfloat16
    autocast. The geometry, SSIM, ICP and the loss reductions always run in float32. Replaces
    `mixed_precision` ("no" reads as "fp32"); see `vid2depth.precision`."""
    sync_batch_norm: bool = False
    """Under torchrun, compute batch-norm statistics over the global batch (SyncBatchNorm, CUDA
    only); otherwise each process normalises with the statistics of its own share."""
    val_min_depth: float = 1e-3
    """Validation depth metrics: ground truth below this is ignored (metres)."""
    val_max_depth: float = 80.0
    """Validation depth metrics: ground truth above this is ignored and predictions are capped."""
    select_by: str = "auto"
    """The validation value that picks `best.pt` (lower is better): "abs_rel" (median-scaled
    depth error; needs ground truth in the validation split), "photometric" (the weighted
    reconstruction and SSIM terms, without smoothness, which a shrinking disparity lowers),
    "loss" (the whole validation loss, smoothness included: the earlier rule), or "auto":
    abs_rel when the validation split has ground truth, else photometric."""
    ema_decay: float | None = None
    """Validate and checkpoint an exponential moving average of the weights with this decay per
    step (e.g. 0.99, warmed up as `trainer.ema_decay_at`); the raw weights are kept in the
    checkpoint to resume. None: the raw weights, as the release. On the demo 0.99 lowered the ATE
    but lagged the depth while it still improved fast (docs/ego_motion.md)."""
    lr_decay_fraction: float = 0.0
    """Over this last fraction of the run (of `max_steps`, of all epochs, or of
    `time_budget_s`, whichever ends first) the learning rate falls linearly to zero; 0: constant."""
    pose_warmup_steps: int = 0
    """Train only the ego-motion network for this many first steps (the depth network's
    parameters get no update; its batch-norm statistics still follow the data): on hand-held
    video, a near-constant depth and the right rotation explain most of a frame pair, so the pose
    network can learn the rotation before depth starts absorbing it (docs/handheld.md). 0: both
    from the start, as the paper."""
    rotation_pretrain_steps: int = 0
    """Train only the ego-motion network, on the rotation-consistency loss alone
    (`loss.rotation_consistency_weight`'s, unweighted; no depth network runs), for this many first
    steps, each a few per cent of a full step: the network learns to measure rotation from the
    frames before the photometric loss lets it read the motion off the scene's look
    (docs/ego_motion.md section 9). They count as steps of `max_steps`. 0: none, as the paper."""
    automask_warmup_steps: int = 0
    """With `loss.automask` or `loss.icp_mask_moving`: train this many first steps without the
    auto-mask (the paper's photometric terms and 3D loss; `min_reprojection` stays as set). The
    mask drops every pixel whose unwarped source beats its warp, and early on the warp is wrong
    nearly everywhere, so a region whose depth starts wrong (the near road) is dropped and never
    corrected; with the warm-up the static scene is learned first and the mask then drops what
    moves with the camera. 0: the mask from the start, as monodepth2."""
    intrinsics_hold_steps: int = 0
    """With `model.learn_intrinsics`: the intrinsics head gets no update for this many first
    steps, so the camera stays at its start (`UNKNOWN_CAMERA_HFOV_DEG`) while depth and
    ego-motion begin to learn. Early on a shorter focal length shrinks every predicted flow and
    lowers the loss whatever the truth (the README's "Learned intrinsics"); the focal length
    is determined by rotation once the motion is learned. 0: learned from the first step."""
    collapse_spread: float = 0.3
    """Warn that the depth network has collapsed to a near-constant depth when the validation's
    ``depth_spread`` (the predicted depth's std / mean per image, averaged) is below this at a
    step >= `collapse_check_from`; 0 never warns. Measured (docs/handheld.md): collapsed runs
    0.04 (the hand-held video) and 0.10-0.25 (the synthetic bike at stride 3, steps 145-600), the
    demo's street run 0.77-1.02 from step 290 on."""
    collapse_check_from: int = 300
    """The first step whose validation is checked for a collapse: an untrained depth network can
    be near-constant too (depth_spread 0.05 on the tests' corridor at initialisation)."""

    def __post_init__(self) -> None:
        for name in ("lr", "batch_size", "epochs", "log_every", "checkpoint_every", "max_nonfinite_steps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"train.{name} must be > 0, got {getattr(self, name)}")
        for name in ("beta1", "beta2"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be in [0, 1), got {getattr(self, name)}")
        if not self.weight_decay >= 0:
            raise ValueError(f"train.weight_decay must be >= 0, got {self.weight_decay}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"train.max_steps must be >= 1 or None, got {self.max_steps}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"train.time_budget_s must be > 0 or None, got {self.time_budget_s}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ValueError(f"train.grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}")
        if self.seed < 0:
            raise ValueError(f"train.seed must be >= 0 (it seeds numpy generators), got {self.seed}")
        if self.image_log_every < 0:
            raise ValueError(f"train.image_log_every must be >= 0, got {self.image_log_every}")
        if not (self.device in DEVICES or re.fullmatch(r"cuda:\d+", self.device)):
            raise ValueError(f"train.device must be one of {DEVICES} or 'cuda:N', got {self.device!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.select_by not in SELECT_BY:
            raise ValueError(f"train.select_by must be one of {SELECT_BY}, got {self.select_by!r}")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"train.ema_decay must be in (0, 1) or None, got {self.ema_decay}")
        if self.rotation_pretrain_steps < 0:
            raise ValueError(f"train.rotation_pretrain_steps must be >= 0, got {self.rotation_pretrain_steps}")
        if self.pose_warmup_steps < 0:
            raise ValueError(f"train.pose_warmup_steps must be >= 0, got {self.pose_warmup_steps}")
        if self.automask_warmup_steps < 0:
            raise ValueError(f"train.automask_warmup_steps must be >= 0, got {self.automask_warmup_steps}")
        if self.intrinsics_hold_steps < 0:
            raise ValueError(f"train.intrinsics_hold_steps must be >= 0, got {self.intrinsics_hold_steps}")
        if not self.collapse_spread >= 0:
            raise ValueError(f"train.collapse_spread must be >= 0, got {self.collapse_spread}")
        if self.collapse_check_from < 0:
            raise ValueError(f"train.collapse_check_from must be >= 0, got {self.collapse_check_from}")
        if not 0 <= self.lr_decay_fraction <= 1:
            raise ValueError(f"train.lr_decay_fraction must be in [0, 1], got {self.lr_decay_fraction}")
        if not 0 < self.val_min_depth < self.val_max_depth:
            raise ValueError(
                f"train.val_min_depth and val_max_depth must satisfy 0 < min < max, "
                f"got {self.val_min_depth}, {self.val_max_depth}"
            )


@dataclass(frozen=True)
class Config:
    """The whole tree; build it with `Config(...)`, `Config.from_dict` or `load_config`."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        for name, group in (("data", DataConfig), ("model", ModelConfig), ("loss", LossConfig), ("train", TrainConfig)):
            if not isinstance(getattr(self, name), group):
                raise ValueError(f"Config.{name} must be a {group.__name__}, got {type(getattr(self, name)).__name__}")
        if self.data.num_frames != self.model.num_frames:
            raise ValueError(
                f"data.num_frames ({self.data.num_frames}) must equal model.num_frames ({self.model.num_frames})"
            )
        problem = frame_size_problem(self.data.height, self.data.width, self.loss.num_scales)
        if problem:
            raise ValueError(problem)
        if self.loss.refine_motion > 0 and (self.data.height % 4 or self.data.width % 4):
            # Its coarsest level (the trainer's REFINE_LEVELS) averages the frames over 4 x 4 pixels.
            raise ValueError(f"loss.refine_motion aligns at a quarter of the frame size: data.height x data.width "
                             f"({self.data.height}x{self.data.width}) must be divisible by 4")
        if self.train.intrinsics_hold_steps > 0 and not self.model.learn_intrinsics:
            raise ValueError("train.intrinsics_hold_steps holds the learned intrinsics; it needs model.learn_intrinsics")
        consistency = self.loss.rotation_consistency_weight > 0 or self.train.rotation_pretrain_steps > 0
        if self.model.learn_intrinsics and consistency and (
            not self.model.motion_is_focal_relative or self.train.rotation_pretrain_steps > 0
        ):
            # Its turns are homographies K R K^-1 of the data's K, which learned intrinsics replace:
            # with metric motions a turn of the data's camera is not one of the learned camera.
            # With focal-relative motions the network's output stands for image motion, which the
            # data's K reads as that camera's rotation whatever the learned K (forward_losses).
            raise ValueError(
                "the rotation-consistency loss turns the frames with the data's intrinsics, which "
                "model.learn_intrinsics replaces: with learned intrinsics it needs model.focal_relative_motion, "
                "and train.rotation_pretrain_steps cannot be used"
            )

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict of builtin types (tuples become lists), safe for YAML and checkpoints."""
        return {name: _group_to_dict(getattr(self, name)) for name in GROUPS}

    def in_effect(self) -> dict[str, dict[str, Any]]:
        """`to_dict` without the fields that change nothing here (`LEARNED_CAMERA_FIELDS` when the
        intrinsics are not learned), for comparing two runs' configs."""
        tree = self.to_dict()
        if not self.model.learn_intrinsics:
            for name in LEARNED_CAMERA_FIELDS:
                del tree["model"][name]
        return tree

    @classmethod
    def from_dict(cls, tree: Mapping[str, Any]) -> Config:
        """Build and validate from a nested mapping; missing fields take their defaults.

        Raises:
            ValueError: on an unknown group or field (naming it) or a value of the wrong type.
        """
        if not isinstance(tree, Mapping):
            raise ValueError(f"config must be a mapping of groups, got {type(tree).__name__}")
        unknown = sorted(set(tree) - set(GROUPS))
        if unknown:
            raise ValueError(f"unknown config group(s) {unknown}; known: {list(GROUPS)}")
        groups = {}
        for name, group_cls in GROUPS.items():
            values = tree.get(name) or {}
            if not isinstance(values, Mapping):
                raise ValueError(f"config group {name!r} must be a mapping, got {type(values).__name__}")
            groups[name] = _group_from_dict(group_cls, name, values)
        return cls(**groups)

    def with_overrides(self, overrides: Sequence[str]) -> Config:
        """A new validated config with dotted overrides applied, e.g. ``["train.lr=1e-4"]``.

        Values of string fields are taken verbatim; others are parsed as YAML (``1e-4``, ``true``,
        ``null``, ``[0.9, 1.1]``) and then checked against the field's type.
        """
        tree = self.to_dict()
        for item in overrides:
            key, sep, text = item.partition("=")
            parts = key.strip().split(".")
            if not sep or len(parts) != 2 or not all(parts):
                raise ValueError(f"override {item!r} must look like GROUP.FIELD=VALUE, e.g. train.lr=1e-4")
            group, name = parts
            if group not in GROUPS:
                raise ValueError(f"override {item!r}: unknown group {group!r}; known: {list(GROUPS)}")
            if f"{group}.{name}" in LEGACY_FIELDS:
                # Taken verbatim, like the string field it was.
                name, value = LEGACY_FIELDS[f"{group}.{name}"](text)
                tree[group][name] = value
                continue
            if name not in {f.name for f in fields(GROUPS[group])}:
                raise ValueError(f"override {item!r}: unknown field {group}.{name}")
            if typing.get_type_hints(GROUPS[group])[name] is str:
                # Taken verbatim: a path such as "runs/a: b" or "2024" must stay a string.
                tree[group][name] = text
                continue
            try:
                tree[group][name] = yaml.safe_load(text)
            except yaml.YAMLError as error:
                raise ValueError(f"override {item!r}: value is not valid YAML ({error})") from None
        return Config.from_dict(tree)


def frame_size_problem(height: int, width: int, num_scales: int) -> str | None:
    """Why `height x width` frames cannot be trained with `num_scales` loss scales, or None."""
    # Each loss scale s needs the frame size divisible by 2^s, so that every pyramid level
    # has integer size and the intrinsics pyramid matches it exactly.
    factor = 2 ** (num_scales - 1)
    if height % factor or width % factor:
        return (f"data.height x data.width ({height}x{width}) must be divisible by "
                f"2^(loss.num_scales - 1) = {factor}")
    return None


GROUPS: dict[str, type] = {"data": DataConfig, "model": ModelConfig, "loss": LossConfig, "train": TrainConfig}


def _group_to_dict(group: Any) -> dict[str, Any]:
    return {f.name: list(v) if isinstance(v := getattr(group, f.name), tuple) else v for f in fields(group)}


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check `value` against a field's type hint, allowing int -> float and list -> tuple."""
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in (o for o in options if o is not type(None)):
            try:
                return _coerce(value, option, where)
            except ValueError as error:
                errors.append(str(error))
        raise ValueError(errors[0])
    if origin is tuple:
        items = typing.get_args(hint)
        if len(items) == 2 and items[1] is Ellipsis:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"{where} must be a list, got {value!r}")
            return tuple(_coerce(v, items[0], f"{where}[{i}]") for i, v in enumerate(value))
        if not isinstance(value, (list, tuple)) or len(value) != len(items):
            raise ValueError(f"{where} must be a list of {len(items)} values, got {value!r}")
        return tuple(_coerce(v, h, f"{where}[{i}]") for i, (v, h) in enumerate(zip(value, items)))
    # bool is a subclass of int in Python; a flag given where a number belongs is a mistake.
    if hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        # PyYAML reads exponent-only numbers such as 1e-4 (no dot) as strings.
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
    elif hint is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"{where}: unsupported config type {hint!r}")
    raise ValueError(f"{where} must be {getattr(hint, '__name__', hint)}, got {value!r}")


def _legacy_precision(old: Any) -> tuple[str, str]:
    if old is False:  # YAML reads an unquoted `no` as false
        old = "no"
    if old not in LEGACY_MIXED_PRECISION:
        raise ValueError(f"train.mixed_precision must be one of {list(LEGACY_MIXED_PRECISION)}, got {old!r}")
    return "precision", LEGACY_MIXED_PRECISION[old]


LEGACY_FIELDS: dict[str, Any] = {
    "data.root": lambda root: ("roots", [root] if root else []),
    "train.mixed_precision": _legacy_precision,
}
"""Fields of older configs and checkpoints, each mapped to `(field, value)` of today's tree."""


def _upgrade_legacy(name: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """`values` of group `name` with legacy fields renamed (refusing one given both ways)."""
    values = dict(values)
    for key, upgrade in LEGACY_FIELDS.items():
        group, old = key.split(".")
        if group == name and old in values:
            new, value = upgrade(values.pop(old))
            if values.get(new):
                raise ValueError(f"config sets both {key} (the older name) and {group}.{new}; keep {group}.{new}")
            values[new] = value
    return values


def _group_from_dict(group_cls: type, name: str, values: Mapping[str, Any]) -> Any:
    values = _upgrade_legacy(name, values)
    hints = typing.get_type_hints(group_cls)
    known = {f.name for f in fields(group_cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown field(s) in config group {name!r}: {unknown}")
    kwargs = {key: _coerce(value, hints[key], f"{name}.{key}") for key, value in values.items()}
    return group_cls(**kwargs)


def load_config(
    path: str | Path | None = None, overrides: Sequence[str] = (), base: Config | None = None
) -> Config:
    """`base` (default: the defaults), then the fields set in the YAML file at `path`, then
    dotted `overrides`; validated once at the end of each layer.

    Raises:
        FileNotFoundError: when `path` does not exist.
        ValueError: naming the file or the override, for invalid YAML, unknown fields or values.
    """
    config = Config() if base is None else base
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: config file not found")
        try:
            tree = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as error:
            raise ValueError(f"{path}: not valid YAML ({error})") from None
        if not isinstance(tree, Mapping):
            raise ValueError(f"{path}: a config file must map group names to fields, got {type(tree).__name__}")
        merged = config.to_dict()
        for group, values in tree.items():
            if not isinstance(values, Mapping):
                raise ValueError(f"{path}: config group {group!r} must be a mapping, got {type(values).__name__}")
            merged.setdefault(group, {}).update(_upgrade_legacy(group, values))
        try:
            config = Config.from_dict(merged)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
    return config.with_overrides(overrides)


def config_to_yaml(config: Config) -> str:
    return yaml.safe_dump(config.to_dict(), sort_keys=False)
