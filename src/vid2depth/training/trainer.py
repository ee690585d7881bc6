"""The training loop: `train(config, out_dir, resume)`.

Run folder layout:

    RUN/config.yaml            the validated config of the run
    RUN/checkpoints/last.pt    written every `train.checkpoint_every` steps, after each epoch,
                               at the end and on SIGTERM
    RUN/checkpoints/best.pt    the checkpoint with the best validation metric so far
                               (`train.select_by`)
    RUN/checkpoints/step_XXXXXXX.pt   copies of periodic checkpoints (`train.keep_step_checkpoints`)
    RUN/tensorboard/           scalars (each loss term) and images (depth, warped frames, masks)
    RUN/metrics.jsonl          one line per validation (with several data folders, each
                               folder's metrics under "val_folders", the aggregate under "val";
                               "precision": what the networks ran in)
    RUN/train_log.jsonl        one line per logged step, and one per skipped step

A "step" is one batch taken from the data, including batches skipped for a non-finite loss or
gradient, so the step number alone fixes the position in the data order. The data order is a
pure function of (seed, epoch), augmentations of (seed, epoch, index), and a checkpoint holds
the model, optimizer, step and RNG states, so a resumed run continues exactly where the
checkpoint was written.

Under torchrun each process trains on its share of every global batch through
DistributedDataParallel (which averages the gradients, so W processes take the same steps as one
process with the whole batch, batch norm aside: see `train.sync_batch_norm`). Side effects
(logging, validation, checkpoints) happen on rank 0 only, behind `DistInfo.is_main`; decisions
that must agree (skip a non-finite step, stop) are reduced over the ranks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel
from torch.utils.tensorboard import SummaryWriter
from tqdm.auto import tqdm

from vid2depth.config import Config, LossConfig, TrainConfig, config_to_yaml
from vid2depth.data.dataset import EpochBatchSampler, ExampleDataset, MixedDataset, make_loader, raise_batch_errors
from vid2depth.data.format import intrinsics_known
from vid2depth.eval.metrics import average_metrics, compute_depth_metrics, depth_spread
from vid2depth.geometry.align import LEVELS as ALIGN_LEVELS, align
from vid2depth.geometry.camera import fields_of_view, transfer_intrinsics
from vid2depth.losses.total import compute_losses
from vid2depth.losses.rotation import rotation_consistency_loss, turned_snippets
from vid2depth.models import build_models, disp_to_depth
from vid2depth.models.pose_net import OUTPUT_SCALE as POSE_OUTPUT_SCALE
from vid2depth.models.pose_net import focal_relative, start_focal
from vid2depth.fileio import atomic_write
from vid2depth.precision import autocast, resolve_precision
from vid2depth.training.checkpoint import init_weights_from, load_checkpoint, save_checkpoint
from vid2depth.training.distributed import (
    DistInfo,
    any_rank,
    barrier,
    cleanup,
    device_for,
    env_dist_info,
    init_distributed,
    max_over_ranks,
)

RESUME_MAY_CHANGE = frozenset(
    {
        "data.roots",
        "data.num_workers",
        "train.epochs",
        "train.max_steps",
        "train.time_budget_s",
        "train.device",
        "train.precision",
        "train.log_every",
        "train.image_log_every",
        "train.checkpoint_every",
        "train.keep_step_checkpoints",
        "train.max_nonfinite_steps",
        "train.collapse_spread",
        "train.collapse_check_from",
    }
)
"""Fields a resumed run may change: where the data lies, how long to run, how much to log, and
what hardware runs it (device and precision). Everything else would make the resumed run a
different experiment."""


STOP_REASONS: tuple[str, ...] = ("finished", "max_steps", "time_budget", "sigterm")
"""Why a run stops, least to most urgent (ranks that disagree take the most urgent)."""

STOP_AGREEMENT_EVERY = 10
"""Under torchrun the ranks agree whether to stop (a collective, and a read from the device)
every this many steps and when the step limit is reached, the same steps on every rank. So a
SIGTERM or a spent time budget stops every rank at the same step, at most this many steps late."""


class TrainingDiverged(RuntimeError):
    """Too many steps in a row had a non-finite loss or gradient."""


@dataclass(frozen=True)
class TrainResult:
    """What a call of `train` did."""

    run_dir: Path
    step: int
    """Steps done in total (this call and any before it)."""
    stop_reason: str
    """"finished" (all epochs), "max_steps", "time_budget" or "sigterm"."""
    last_checkpoint: Path
    best_checkpoint: Path | None
    best_metric: str | None
    """Name of the validation value that picks the best checkpoint ("abs_rel", "photometric" or
    "loss"; see `train.select_by`)."""
    best_value: float | None
    val_metrics: dict[str, float] = field(default_factory=dict)
    """The latest validation (empty if none ran in this call)."""
    collapse_warning: str | None = None
    """`collapse_warning`'s line when the latest validation found the depth collapsed, else None."""


@dataclass
class _Progress:
    """The mutable part of a run that a checkpoint saves besides weights and optimizer."""

    step: int = 0
    best_value: float | None = None
    nonfinite_streak: int = 0


@dataclass(frozen=True)
class StepOutcome:
    """One optimizer step, or the reason it was skipped.

    The loss, its terms and the gradient norm stay on the device: reading them stalls an
    accelerator's queue, so `scalars` reads them all at once, on the steps that log.
    """

    loss: torch.Tensor
    terms: dict[str, torch.Tensor]
    visuals: dict[str, torch.Tensor]
    disp: torch.Tensor
    """Finest disparity of the first frame, `(B, 1, H, W)`, for image logs."""
    grad_norm: torch.Tensor
    skipped: str | None = None
    """None, "loss" or "gradient": what was non-finite."""

    def scalars(self) -> dict[str, float]:
        """`loss`, `grad_norm` and every term as floats, in one transfer from the device."""
        names = ["loss", "grad_norm", *self.terms]
        values = torch.stack([self.loss, self.grad_norm.to(self.loss.dtype), *self.terms.values()]).tolist()
        return dict(zip(names, values))


INTRINSICS_TERMS = {"intrinsics/fx": (0, 0), "intrinsics/fy": (1, 1), "intrinsics/cx": (0, 2), "intrinsics/cy": (1, 2)}
"""With `model.learn_intrinsics`, the learned camera's entries that `forward_losses` adds to the
terms (logged as `train/intrinsics/fx`, ..., and averaged over the validation split), by their
place in K."""

REFINE_LEVELS = ALIGN_LEVELS[:2]
"""`loss.refine_motion`'s levels: the alignment's two coarse ones (a quarter and half the frames'
size), where a step is one warp of 7 copies (the start and the rotation's central differences) of
a sixteenth and a quarter of the pixels."""


def forward_losses(
    depth_net: nn.Module,
    pose_net: nn.Module,
    images: torch.Tensor,
    K: torch.Tensor,
    config: Config,
    precision: str,
    loss_config: LossConfig | None = None,
    K_reference: torch.Tensor | None = None,
    rotation_consistency: bool = False,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor], list[list[torch.Tensor]]]:
    """Both networks and the loss on one batch.

    With `model.learn_intrinsics` the ego-motion network also predicts the camera, whose batch
    average (see below) replaces `K`: each example gets it through its own augmentation, the
    resize and crop from `K_reference` to its `K` (`transfer_intrinsics`), so the learned camera
    is that of the data's un-augmented frames.

    Args:
        images: `(B, N, 3, H, W)` in [0, 1]; K: `(B, 3, 3)`.
        precision: what the networks run in, "fp32" or "bf16", as `resolve_precision` resolved
            `config.train.precision` for the run.
        loss_config: overrides `config.loss` (validation turns ICP off).
        K_reference: `(3, 3)` intrinsics of the data's un-augmented frames (the training split's
            median); needed, and only used, with `model.learn_intrinsics`.
        rotation_consistency: add the rotation-consistency term where its weight is on (training
            does; validation does not, since its turns are random).
    Returns:
        `(loss, terms, visuals, disps)`, `disps[frame][scale]` of shape `(B, 1, H / 2^s, W / 2^s)`;
        with learned intrinsics the terms include `INTRINSICS_TERMS`, the camera of the batch.
    """
    batch, frames, _, height, width = images.shape
    learn = config.model.learn_intrinsics
    if learn and K_reference is None:
        raise ValueError("model.learn_intrinsics needs K_reference, the intrinsics of the data's un-augmented frames")
    with autocast(precision, images.device):
        # All frames of all examples go through the depth net as one batch of B * N images.
        flat_disps = depth_net(images.reshape(batch * frames, 3, height, width))
        # (B, N, 3, H, W) -> (B, 3N, H, W): frame 0's RGB, then frame 1's, in sequence order.
        stack = images.reshape(batch, frames * 3, height, width)
        consistency = rotation_consistency and (loss_config or config.loss).rotation_consistency_weight > 0
        extra, angles = None, None
        if consistency:
            # The learned camera is not known before the forward pass; the data's turns the frames.
            K_turns = K
            original, turned, angles = turned_snippets(images, K_turns, (loss_config or config.loss).rotation_consistency_angle)
            extra = torch.cat([original, turned])
        outputs = pose_net(stack, with_intrinsics=learn, extra=extra)
        outputs = outputs if isinstance(outputs, tuple) else (outputs,)
        egomotion = outputs[0]
        K_predicted = outputs[1] if learn else None
        extra_motion = outputs[-1] if consistency else None
    # The geometry, the photometric losses and ICP run in float32 whatever the networks ran in.
    flat_disps = [d.float() for d in flat_disps]
    egomotion = egomotion.float()
    if learn:
        # One camera for the whole batch, the average of the examples' predictions: the data is
        # one camera's video, so the examples differ only by noise, which the average cuts by
        # sqrt(B); and a snippet whose motion does not determine the focal length (no rotation)
        # takes the value its batch's rotating snippets determine. One value per sequence would
        # need a learned value per training sequence, which a new video could not use.
        K_camera = K_predicted.float().mean(dim=0)  # (3, 3)
        K = transfer_intrinsics(K_camera, K_reference, K)  # (B, 3, 3)
    icp_egomotion, unit = None, None
    if config.model.motion_is_focal_relative:
        # The pose network read its output with the learned camera, but it saw each example
        # through that example's zoom and crop (K): read it with K instead, so that its output
        # stands for the pixels it saw. With the learned camera a zoomed example's raw output had
        # to mean the un-zoomed image's pixels, which no network can tell from the frames (a
        # fixed map from measured pixel shifts, "affine_flow", then overshoots by the zoom).
        # Without augmentation K is the learned camera and this changes nothing.
        f0 = start_focal(width)
        unit = focal_relative(torch.ones_like(egomotion), K, f0)
        egomotion = egomotion * (unit / focal_relative(torch.ones_like(egomotion), K_predicted.float(), f0))
        # The motions carry a gradient to the learned K through these scales; the 3D loss's must
        # not reach it (its approximate gradient is for depth and motion): the same motions with
        # the scale's gradient cancelled (value unchanged: unit / unit = 1).
        icp_egomotion = egomotion * (unit.detach() / unit)
    per_scale = [d.reshape(batch, frames, 1, *d.shape[-2:]) for d in flat_disps]  # (B, N, 1, h, w)
    disps = [[d[:, i] for d in per_scale] for i in range(frames)]
    cfg = loss_config or config.loss
    refinement = None
    if cfg.refine_motion > 0:
        refined = refined_motions(images, per_scale[0], egomotion, K, cfg.refine_motion)
        # The distance pulls the network, not the learned camera: through the focal-relative
        # scale a longer focal length would shrink every turn the network got wrong.
        distilled = egomotion if icp_egomotion is None else icp_egomotion
        refinement = (distilled - refined).abs().mean() / POSE_OUTPUT_SCALE
        # Straight through: the losses see the refined motions, the network gets their gradient.
        if unit is None:
            egomotion = egomotion + (refined - egomotion).detach()
        else:
            # In the network's own units (motion = output * unit, unit = f0 / f): the network's
            # gradient is the same, and the learned camera's is the loss's with the refined
            # motions' image motion held, the `(u - cx)^2 / f` growth of the refined turn. Through
            # the metric motions it would also get (refined - predicted) times the loss's slope at
            # the refined turn, which is not zero (the alignment fits other levels and another
            # error) and lengthened the focal length whatever it was (docs/findings.md, "Learned
            # intrinsics").
            output = egomotion / unit  # the gradient of unit cancels: the network's output
            egomotion = unit * (output + (refined / unit - output).detach())
        if icp_egomotion is not None:
            icp_egomotion = icp_egomotion + (refined - icp_egomotion).detach()
    loss, terms, visuals = compute_losses(
        [images[:, i] for i in range(frames)], disps, egomotion, K, cfg, icp_egomotion
    )
    if refinement is not None:
        loss = loss + cfg.refine_motion_weight * refinement
        terms = {**terms, "motion_refinement": refinement.detach()}
    if consistency:
        original_motion, turned_predicted = extra_motion.float().chunk(2)
        if config.model.motion_is_focal_relative:
            # The extra stacks' motions come raw, in units of image motion: read them as motions
            # of the camera the turns were rendered with (the data's K, `K_turns`), whose
            # rotations the angles are. To first order a turn that moves the image by s pixels
            # then teaches the raw output s / f0 whatever the camera, and the learned K reads it
            # back as the real turn; the learned K gets no gradient from this term.
            f0 = start_focal(width)
            original_motion = focal_relative(original_motion, K_turns, f0)
            turned_predicted = focal_relative(turned_predicted, K_turns, f0)
        term = rotation_consistency_loss(original_motion, turned_predicted, angles, POSE_OUTPUT_SCALE,
                                     rotation_only=config.model.motion_model == "vehicle")
        loss = loss + (loss_config or config.loss).rotation_consistency_weight * term
        terms = {**terms, "rotation_consistency": term.detach()}
    if learn:
        terms = {**terms, **{name: K_camera[index].detach() for name, index in INTRINSICS_TERMS.items()}}
    return loss, terms, visuals, disps


def refined_motions(
    images: torch.Tensor, disps: torch.Tensor, egomotion: torch.Tensor, K: torch.Tensor, iterations: int
) -> torch.Tensor:
    """`loss.refine_motion`: the rotation of each motion `T_k_{k+1}` aligned
    (`vid2depth.geometry.align`, the translation held) by warping frame k onto frame k+1 through
    frame k+1's depth, all pairs at once.

    Args:
        images: `(B, N, 3, H, W)`; disps: `(B, N, 1, H, W)` full-resolution disparities;
        egomotion: `(B, N - 1, 6)` float32; K: `(B, 3, 3)`.
    Returns:
        `(B, N - 1, 6)`, no gradient.
    """
    batch, pairs = egomotion.shape[:2]
    sources = images[:, :-1].flatten(0, 1)  # (B (N - 1), 3, H, W), pair-major within each example
    targets = images[:, 1:].flatten(0, 1)
    depths = disp_to_depth(disps[:, 1:].detach().float()).flatten(0, 1)
    K_pairs = K[:, None].expand(batch, pairs, 3, 3).flatten(0, 1)
    refined = align(sources, targets, depths, egomotion.detach().flatten(0, 1), K_pairs, iterations, REFINE_LEVELS,
                    free=(3, 4, 5))
    return refined.reshape(batch, pairs, 6)


def _buffers(*modules: nn.Module) -> list[torch.Tensor]:
    return [b for m in modules for b in m.buffers()]


def train_step(
    depth_net: nn.Module,
    pose_net: nn.Module,
    optimizer: torch.optim.Optimizer,
    images: torch.Tensor,
    K: torch.Tensor,
    config: Config,
    precision: str,
    info: DistInfo = DistInfo(),
    K_reference: torch.Tensor | None = None,
) -> StepOutcome:
    """One step; a non-finite loss or gradient leaves weights, buffers and optimizer untouched.

    `K_reference`: see `forward_losses` (only with `model.learn_intrinsics`).

    Under torchrun a step is skipped on every rank when the loss is non-finite on any of them
    (gradients, being averaged over the ranks, are the same everywhere after backward).

    The step reads one value back from the device, the combined non-finite flag: backward runs
    before the loss is known to be finite (a non-finite loss is rare, and its gradients are
    discarded), so both checks are one read.
    """
    # Batch norm updates its running statistics in the forward pass, before the loss is known.
    saved_buffers = [b.detach().clone() for b in _buffers(depth_net, pose_net)]
    optimizer.zero_grad(set_to_none=True)
    loss, terms, visuals, disps = forward_losses(
        depth_net, pose_net, images, K, config, precision, K_reference=K_reference, rotation_consistency=True
    )
    loss.backward()
    params = [p for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
    grad_norm = torch.nn.utils.get_total_norm([p.grad for p in params])
    nonfinite = torch.stack([~torch.isfinite(loss.detach()), ~torch.isfinite(grad_norm)])
    loss_bad, gradient_bad = any_rank(nonfinite, info)
    skipped = "loss" if loss_bad else "gradient" if gradient_bad else None
    if skipped is None:
        if config.train.grad_clip_norm is not None:
            torch.nn.utils.clip_grads_with_norm_(params, config.train.grad_clip_norm, grad_norm)
        optimizer.step()
    else:
        optimizer.zero_grad(set_to_none=True)
        with torch.no_grad():
            for buffer, saved in zip(_buffers(depth_net, pose_net), saved_buffers):
                buffer.copy_(saved)
    return StepOutcome(loss.detach(), terms, visuals, disps[0][0].detach(), grad_norm.detach(), skipped)


@torch.no_grad()
def validate(
    depth_net: nn.Module,
    pose_net: nn.Module,
    dataset: ExampleDataset,
    config: Config,
    device: torch.device,
    precision: str,
    K_reference: torch.Tensor | None = None,
) -> dict[str, float]:
    """Photometric loss (without the 3D term) over a split, and median-scaled depth metrics
    against ground truth (every frame of every example) where the split has it.

    Args:
        K_reference: see `forward_losses` (only with `model.learn_intrinsics`).
    Returns:
        ``loss``, ``loss/<term>``, ``photometric`` (``loss`` without the weighted smoothness
        term), ``depth_spread`` (the predicted depth's std / mean over each image, averaged over
        every frame of every example: near 0 when the depth network has collapsed), with learned
        intrinsics their average over the split (``intrinsics/fx``, ..., `INTRINSICS_TERMS`) and,
        with ground truth, the metrics of `vid2depth.eval.metrics.average_metrics` (``abs_rel``,
        ``rmse``, ...).
    """
    was_training = depth_net.training
    depth_net.eval()
    pose_net.eval()
    loss_config = dataclasses.replace(config.loss, icp_weight=0.0)
    sampler = EpochBatchSampler(len(dataset), config.train.batch_size, config.train.seed, shuffle=False, drop_last=False)
    loader = make_loader(dataset, sampler, config.data.num_workers, pin_memory=device.type == "cuda")
    sums: dict[str, float] = {}
    count = 0
    per_image: list[dict[str, float] | None] = []
    spreads: list[float] = []
    try:
        for batch in loader:
            raise_batch_errors(batch)
            images = batch["images"].to(device, non_blocking=True)
            K = batch["K"].to(device, non_blocking=True)
            loss, terms, _, disps = forward_losses(
                depth_net, pose_net, images, K, config, precision, loss_config, K_reference
            )
            size = images.shape[0]
            count += size
            photometric = loss - loss_config.smoothness_weight * terms["smoothness"]
            values = {"loss": loss, "photometric": photometric}
            values.update({k if k in INTRINSICS_TERMS else f"loss/{k}": v for k, v in terms.items()})
            for name, value in values.items():
                sums[name] = sums.get(name, 0.0) + float(value) * size
            gt = batch["depth"].numpy() if "depth" in batch else None  # (B, N, 1, H, W)
            for frame, frame_disps in enumerate(disps):
                pred = disp_to_depth(frame_disps[0]).cpu().numpy()  # (B, 1, H, W)
                spreads.extend(depth_spread(image[0]) for image in pred)
                if gt is not None:
                    for b in range(size):
                        per_image.append(
                            compute_depth_metrics(
                                gt[b, frame, 0],
                                pred[b, 0],
                                config.train.val_min_depth,
                                config.train.val_max_depth,
                                median_scaling=True,
                                crop=None,
                            )
                        )
    finally:
        depth_net.train(was_training)
        pose_net.train(was_training)
    metrics = {name: value / count for name, value in sums.items()}
    metrics["depth_spread"] = float(np.mean(spreads))
    if per_image:
        metrics.update(average_metrics(per_image))
    return metrics


def validate_folders(
    depth_net: nn.Module,
    pose_net: nn.Module,
    dataset: MixedDataset,
    config: Config,
    device: torch.device,
    precision: str,
    K_reference: torch.Tensor | None = None,
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """`validate` on each folder's split, and their aggregate.

    Returns:
        `(aggregate, per_folder)`: the aggregate averages each value over the folders that have
        it, weighted by their numbers of examples (so it is the value over the union of the
        splits); `per_folder` maps each folder's label to its metrics, empty with one folder.
    """
    if len(dataset.parts) == 1:
        return validate(depth_net, pose_net, dataset.parts[0], config, device, precision, K_reference), {}
    per_folder = {
        label: validate(depth_net, pose_net, part, config, device, precision, K_reference)
        for label, part in zip(dataset.labels, dataset.parts)
    }
    aggregate = {}
    for name in {name for metrics in per_folder.values() for name in metrics}:
        pairs = [(metrics[name], size) for metrics, size in zip(per_folder.values(), dataset.sizes) if name in metrics]
        aggregate[name] = sum(value * size for value, size in pairs) / sum(size for _, size in pairs)
    return dict(sorted(aggregate.items())), per_folder


@dataclass(frozen=True)
class RunPaths:
    """Where a run writes its files."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def last(self) -> Path:
        return self.checkpoints / "last.pt"

    @property
    def best(self) -> Path:
        return self.checkpoints / "best.pt"

    def step_checkpoint(self, step: int) -> Path:
        return self.checkpoints / f"step_{step:07d}.pt"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def train_log(self) -> Path:
        return self.root / "train_log.jsonl"


def selection_metric(select_by: str, has_depth: bool, split: str) -> str:
    """The validation value that picks `best.pt` under `train.select_by` (see its docstring).

    Raises:
        ValueError: "abs_rel" asked for where the validation split has no ground truth.
    """
    if select_by == "auto":
        return "abs_rel" if has_depth else "photometric"
    if select_by == "abs_rel" and not has_depth:
        raise ValueError(f"train.select_by=abs_rel needs ground-truth depth in the validation split {split}, which has none")
    return select_by


def ema_decay_at(decay: float, step: int) -> float:
    """The moving average's decay after `step` steps: `min(decay, (1 + step) / (10 + step))`, as
    TensorFlow's ExponentialMovingAverage with num_updates, so that the average does not carry the
    first, random weights along for about `1 / (1 - decay)` steps."""
    return min(decay, (1 + step) / (10 + step))


def ema_average(decay: float, step: Callable[[], int]) -> Callable[..., None]:
    """An `AveragedModel` update (`multi_avg_fn`) with the decay of `ema_decay_at(decay, step())`;
    the step is read on the host, so the update never waits for the device."""

    def average(averages: list[torch.Tensor], current: list[torch.Tensor], num_averaged: torch.Tensor) -> None:
        torch._foreach_lerp_(averages, current, 1.0 - ema_decay_at(decay, step()))

    return average


def make_optimizer(params: list[nn.Parameter], cfg: TrainConfig) -> torch.optim.Adam:
    """Adam with the run's settings, fused: one pass over each parameter instead of a dozen
    elementwise ops with their temporaries (benchmarks/results.md), equal to the per-parameter
    loop's update within float32 rounding. A resumed run takes the setting its checkpoint saved
    (checkpoints of older versions: the loop)."""
    return torch.optim.Adam(
        params, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), weight_decay=cfg.weight_decay, fused=True
    )


def _config_differences(a: Config, b: Config) -> list[str]:
    tree_a, tree_b = a.in_effect(), b.in_effect()
    return [
        f"{group}.{name}"
        for group in tree_a
        for name in sorted(tree_a[group].keys() | tree_b[group].keys())
        if tree_a[group].get(name) != tree_b[group].get(name)
    ]


def _rng_state() -> dict[str, Any]:
    """Every global RNG as tensors and builtin types (so the checkpoint loads with weights_only)."""
    np_state = np.random.get_state()
    py_version, py_internal, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {
            "name": np_state[0],
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {"version": py_version, "internal": list(py_internal), "gauss": py_gauss},
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        # Only the devices this process sees: a run saved on 8 GPUs may resume on 1, or under
        # per-rank CUDA_VISIBLE_DEVICES.
        for index, cuda_state in enumerate(state["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state, index)
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with open(path, "a") as handle:
        handle.write(json.dumps(record) + "\n")


def _truncate_jsonl(path: Path, step: int) -> None:
    """Drop the records after `step`: a resumed run writes them again."""
    if not path.is_file():
        return
    kept = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line).get("step", 0) <= step]
    text = "".join(line + "\n" for line in kept)
    atomic_write(path, lambda handle: handle.write(text.encode()))


@contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    """Deterministic kernels for the duration of a run, restoring the global flags afterwards."""
    previous = (
        torch.are_deterministic_algorithms_enabled(),
        torch.backends.cudnn.deterministic,
        torch.backends.cudnn.benchmark,
    )
    if enabled:
        # cuBLAS needs a fixed workspace to be deterministic; it reads this when it starts.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True)
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0])
        torch.backends.cudnn.deterministic = previous[1]
        torch.backends.cudnn.benchmark = previous[2]


@contextmanager
def _sigterm_flag() -> Iterator[threading.Event]:
    """An event set by SIGTERM while the block runs (handlers can only be set from the main thread)."""
    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: event.set())
    try:
        yield event
    finally:
        signal.signal(signal.SIGTERM, previous)


def collapse_warning(spread: float, config: TrainConfig, step: int) -> str | None:
    """The warning line when the validation at `step` found the depth collapsed (its
    `depth_spread` below `config.collapse_spread`, from step `config.collapse_check_from` on), else None."""
    threshold = config.collapse_spread
    if step < config.collapse_check_from or not spread < threshold:
        return None
    return (
        f"warning: the depth network has collapsed to a near-constant depth at step {step} (validation "
        f"depth_spread, std/mean per image, {spread:.3f} < train.collapse_spread {threshold:g}); likely causes: "
        f"too little parallax between frames (a larger frame stride: prepare video --every auto or --every N), "
        f"rotation-dominated camera motion (hand-held shake), or objects moving ahead with the camera "
        f"(--set loss.automask=true); see docs/findings.md"
    )


def _log_images(writer: Any, outcome: StepOutcome, step: int) -> None:
    disp = outcome.disp[0]  # (1, H, W), first example, first frame
    writer.add_image("depth/disp_frame0", (disp - disp.min()) / (disp.max() - disp.min() + 1e-12), step)
    for name, visual in outcome.visuals.items():
        writer.add_image(name, visual[0].clamp(0.0, 1.0), step)


class _Run:
    """The state of one call of `train`; `train` below is its only user."""

    def __init__(self, config: Config, out_dir: Path, resume: bool, info: DistInfo, device: torch.device) -> None:
        self.paths = RunPaths(out_dir)
        self.info = info
        self.device = device
        self.precision = resolve_precision(config.train.precision, device, (config.data.height, config.data.width))
        state = None
        if resume:
            state = load_checkpoint(self.paths.last, map_location="cpu")
            saved = Config.from_dict(state["config"])
            changed = [name for name in _config_differences(saved, config) if name not in RESUME_MAY_CHANGE]
            if changed:
                raise ValueError(
                    f"{self.paths.last}: cannot resume with a different {', '.join(changed)} "
                    f"(a resumed run may change only {', '.join(sorted(RESUME_MAY_CHANGE))})"
                )
        elif self.paths.last.exists():
            raise ValueError(
                f"{out_dir} already holds a run ({self.paths.last}); pass --resume to continue it "
                f"or choose another --out"
            )
        self.config = config
        train_cfg = config.train

        self.train_set = MixedDataset(
            config.data, config.data.train_split, augment=config.data.augment, seed=train_cfg.seed, load_depth=False
        )
        self.val_set = MixedDataset(config.data, config.data.val_split, augment=False, seed=train_cfg.seed)
        # Now rather than at the end of the first epoch, with nothing saved yet.
        self.val_set.check_every_example()
        # The camera of the training data, for users of the checkpoint that know no other (infer).
        self.train_intrinsics = self.train_set.median_intrinsics()
        # The frames whose camera model.learn_intrinsics learns (see forward_losses).
        self.K_reference = torch.as_tensor(self.train_intrinsics, dtype=torch.float32, device=device)
        if len(self.train_set) < train_cfg.batch_size:
            raise ValueError(
                f"{', '.join(config.data.roots)}: the {config.data.train_split} split has {len(self.train_set)} "
                f"examples, fewer than train.batch_size={train_cfg.batch_size}"
            )
        self.sampler = EpochBatchSampler(
            len(self.train_set), train_cfg.batch_size, train_cfg.seed, shuffle=True, drop_last=True,
            rank=info.rank, world_size=info.world_size,
            folder_sizes=self.train_set.sizes, folder_weights=config.data.weights,
        )
        self.steps_per_epoch = len(self.sampler)
        self.total_steps = train_cfg.epochs * self.steps_per_epoch
        if train_cfg.max_steps is not None:
            self.total_steps = min(self.total_steps, train_cfg.max_steps)

        torch.manual_seed(train_cfg.seed)
        self.depth_net, self.pose_net = build_models(config.model)
        self.init_source: dict[str, str] | None = None
        """The checkpoint this run started from (`train.init_from`): its path and digest."""
        if state is not None:
            self.init_source = state.get("init_from")
        elif train_cfg.init_from:
            self.init_source = init_weights_from(train_cfg.init_from, config, self.depth_net, self.pose_net)
        self.depth_net.to(self.device).train()
        self.pose_net.to(self.device).train()
        self.optimizer = make_optimizer([*self.depth_net.parameters(), *self.pose_net.parameters()], train_cfg)
        self.progress = _Progress()
        if state is not None:
            if state["steps_per_epoch"] != self.steps_per_epoch:
                raise ValueError(
                    f"{self.paths.last}: the run had {state['steps_per_epoch']} steps per epoch, the data now "
                    f"gives {self.steps_per_epoch}; the {config.data.train_split} split changed since"
                )
            # With an EMA the checkpoint's networks are the averages; the raw weights lie beside them.
            weights = state.get("train_weights", state)
            self.depth_net.load_state_dict(weights["depth_net"])
            self.pose_net.load_state_dict(weights["pose_net"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.progress = _Progress(state["step"], state["best_value"], state["nonfinite_streak"])
            _set_rng_state(state["rng"])
        self.learned_intrinsics: list[list[float]] | None = None if state is None else state.get("learned_intrinsics")
        """With `model.learn_intrinsics`: the learned K (at data.height x data.width) of the latest
        validation, the average over its split."""
        self.first_step = self.progress.step
        # The networks as the training step calls them: under torchrun wrapped in DDP, which
        # averages gradients over the ranks; state, validation and export use the plain modules.
        self.step_depth_net, self.step_pose_net = self.depth_net, self.pose_net
        if info.enabled:
            if train_cfg.sync_batch_norm:
                self.depth_net = nn.SyncBatchNorm.convert_sync_batchnorm(self.depth_net)
                self.pose_net = nn.SyncBatchNorm.convert_sync_batchnorm(self.pose_net)
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            self.step_depth_net = DistributedDataParallel(self.depth_net, device_ids=device_ids)
            self.step_pose_net = DistributedDataParallel(self.pose_net, device_ids=device_ids)
        # The averages follow the parameters; batch-norm statistics are copied from the live nets.
        self.ema: list[AveragedModel] = []
        if train_cfg.ema_decay is not None:
            average = ema_average(train_cfg.ema_decay, lambda: self.progress.step)
            self.ema = [AveragedModel(net, multi_avg_fn=average, use_buffers=False) for net in self.nets]
            if state is not None and "train_weights" in state:
                for ema, name in zip(self.ema, ("depth_net", "pose_net")):
                    ema.module.load_state_dict(state[name])
                    ema.n_averaged.fill_(1)  # continue averaging rather than restart from a copy
        self.best_metric = selection_metric(train_cfg.select_by, self.val_set.has_depth, config.data.val_split)
        self.collapse: str | None = None
        """The collapse warning of the latest validation, None when it found none."""
        self.writer = None
        if info.is_main:
            self._open_outputs(resumed=state is not None)

    def _open_outputs(self, resumed: bool) -> None:
        self.paths.checkpoints.mkdir(parents=True, exist_ok=True)
        text = config_to_yaml(self.config)
        atomic_write(self.paths.config, lambda handle: handle.write(text.encode()))
        if resumed:
            for path in (self.paths.metrics, self.paths.train_log):
                _truncate_jsonl(path, self.progress.step)
        self.writer = SummaryWriter(str(self.paths.tensorboard), purge_step=self.progress.step if resumed else None)

    @property
    def nets(self) -> tuple[nn.Module, nn.Module]:
        """The plain depth and pose networks that the optimizer trains."""
        return self.depth_net, self.pose_net

    @property
    def eval_nets(self) -> tuple[nn.Module, nn.Module]:
        """The networks validation and checkpoints use: the moving averages when there are."""
        return (self.ema[0].module, self.ema[1].module) if self.ema else self.nets

    def update_ema(self) -> None:
        for ema, net in zip(self.ema, self.nets):
            ema.update_parameters(net)

    def state(self) -> dict[str, Any]:
        depth_net, pose_net = self.eval_nets
        raw = {"train_weights": {"depth_net": self.depth_net.state_dict(), "pose_net": self.pose_net.state_dict()}}
        return {
            "config": self.config.to_dict(),
            "depth_net": depth_net.state_dict(),
            "pose_net": pose_net.state_dict(),
            **(raw if self.ema else {}),
            "optimizer": self.optimizer.state_dict(),
            "step": self.progress.step,
            "epoch": self.progress.step // self.steps_per_epoch,
            "steps_per_epoch": self.steps_per_epoch,
            "best_value": self.progress.best_value,
            "best_metric": self.best_metric,
            "nonfinite_streak": self.progress.nonfinite_streak,
            "rng": _rng_state(),
            "train_intrinsics": self.train_intrinsics.tolist(),
            "init_from": self.init_source,
            "precision": self.precision,
            **({"learned_intrinsics": self.learned_intrinsics} if self.config.model.learn_intrinsics else {}),
        }

    def save(self, best: bool = False) -> None:
        if not self.info.is_main:
            return
        state = self.state()
        save_checkpoint(self.paths.last, state)
        if best:
            save_checkpoint(self.paths.best, state)

    def validate_and_record(self) -> dict[str, float]:
        """Validate, append to metrics.jsonl, and write best.pt (and last.pt) when it improved."""
        metrics, per_folder = validate_folders(
            *self.eval_nets, self.val_set, self.config, self.device, self.precision, self.K_reference
        )
        learned = {}
        if self.config.model.learn_intrinsics:
            learned = self.record_intrinsics(metrics)
            metrics.update({f"intrinsics/{name}": learned[name] for name in ("hfov_deg", "vfov_deg")})
        value = metrics.get(self.best_metric, float("nan"))
        improved = math.isfinite(value) and (self.progress.best_value is None or value < self.progress.best_value)
        if improved:
            self.progress.best_value = value
        step = self.progress.step
        collapse = collapse_warning(metrics["depth_spread"], self.config.train, step)
        if collapse is not None and self.collapse is None:
            # Once when the depth collapses (again), not at every validation while it stays flat.
            tqdm.write(collapse)
            self.writer.add_text("warnings/collapse", collapse, step)
        self.collapse = collapse
        _append_jsonl(
            self.paths.metrics,
            {"step": step, "epoch": step / self.steps_per_epoch, "val": metrics, "best_metric": self.best_metric,
             "is_best": improved, "precision": self.precision, "collapse": collapse is not None,
             **({"val_folders": per_folder} if per_folder else {}), **({"intrinsics": learned} if learned else {})},
        )
        for name, metric in metrics.items():
            self.writer.add_scalar(f"val/{name}", metric, step)
        for label, folder_metrics in per_folder.items():
            for name, metric in folder_metrics.items():
                self.writer.add_scalar(f"val/{label}/{name}", metric, step)
        self.save(best=improved)
        return metrics

    def record_intrinsics(self, metrics: dict[str, float]) -> dict[str, float]:
        """Keep the validation's learned K for the checkpoint; its entries and fields of view."""
        fx, fy, cx, cy = (metrics[name] for name in INTRINSICS_TERMS)
        self.learned_intrinsics = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
        hfov, vfov = fields_of_view(torch.tensor(self.learned_intrinsics), self.config.data.height, self.config.data.width)
        return {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "hfov_deg": float(hfov), "vfov_deg": float(vfov)}

    def record_step(
        self, outcome: StepOutcome, names: list[str], examples_per_s: float | None
    ) -> dict[str, float] | None:
        """Log a skipped step, or on log steps the step's scalars, which it returns (else None)."""
        step = self.progress.step
        if outcome.skipped is not None:
            record = {"step": step, "skipped": outcome.skipped, "loss": float(outcome.loss), "names": names}
            _append_jsonl(self.paths.train_log, record)
            tqdm.write(f"step {step}: non-finite {outcome.skipped}, step skipped; examples: {', '.join(names)}")
            return None
        scalars = None
        # The first step of each call too, so that a run shorter than log_every has a log.
        if step % self.config.train.log_every == 0 or step == self.first_step + 1:
            scalars = self.log_losses(outcome, examples_per_s)
        every = self.config.train.image_log_every
        if every and step % every == 0:
            _log_images(self.writer, outcome, step)
        return scalars

    def log_losses(self, outcome: StepOutcome, examples_per_s: float | None = None) -> dict[str, float]:
        """One line of train_log.jsonl and the TensorBoard scalars for the current step; the scalars."""
        step = self.progress.step
        scalars = outcome.scalars()
        record = {"step": step, **scalars}
        if examples_per_s is not None:
            record["examples_per_s"] = examples_per_s
            self.writer.add_scalar("train/examples_per_s", examples_per_s, step)
        _append_jsonl(self.paths.train_log, record)
        for name, value in scalars.items():
            self.writer.add_scalar(f"train/{name}", value, step)
        return scalars


def train(config: Config, out_dir: str | Path, resume: bool = False) -> TrainResult:
    """Train both networks on the folders of `config.data.roots`, writing the run into `out_dir`.

    Args:
        resume: continue from `out_dir/checkpoints/last.pt` (model, optimizer, step, RNG states
            and data order); the config may differ only in `RESUME_MAY_CHANGE`. Otherwise a
            non-empty `train.init_from` starts both networks from that checkpoint's weights.

    Raises:
        ValueError / FormatError: bad config, bad data (naming the file), or a run folder that
            already holds a run when `resume` is False.
        FileNotFoundError: nothing to resume from, or no data folder.
        TrainingDiverged: `train.max_nonfinite_steps` steps in a row were non-finite.
    """
    if not config.model.learn_intrinsics:
        for root in config.data.roots:
            if not intrinsics_known(root):
                raise ValueError(
                    f"{root}: the data's intrinsics are unknown (prepared with --unknown-intrinsics); "
                    f"train with --learn-intrinsics (model.learn_intrinsics=true)"
                )
    info = env_dist_info()
    device = device_for(info, config.train.device)
    if config.train.deterministic and device.type != "cpu":
        # grid_sample's and bilinear upsampling's CUDA backward have no deterministic kernel.
        raise ValueError(
            f"train.deterministic needs train.device=cpu, got {device}: bit-exact resume is a CPU "
            f"guarantee (warping and upsampling have no deterministic CUDA backward)"
        )
    if info.enabled:
        if config.train.batch_size % info.world_size:
            raise ValueError(
                f"train.batch_size={config.train.batch_size} (the global batch) must be divisible by the "
                f"number of processes, {info.world_size}"
            )
        if config.train.sync_batch_norm and device.type != "cuda":
            raise ValueError("train.sync_batch_norm needs CUDA devices (PyTorch's SyncBatchNorm has no CPU kernel)")
    started = time.monotonic()
    out_dir = Path(out_dir)
    made_here = info.is_main and not out_dir.exists()
    init_distributed(device)
    try:
        with _deterministic(config.train.deterministic), _sigterm_flag() as sigterm:
            run = _Run(config, out_dir, resume, info, device)
            if info.is_main:
                tqdm.write(f"precision: {run.precision} (train.precision={config.train.precision}, device {device})")
            try:
                return _loop(run, sigterm, started)
            finally:
                if run.writer is not None:
                    run.writer.close()
    except (ValueError, OSError):
        # Bad data found after the run folder was made, before any checkpoint: the folder
        # holds nothing to resume from, so it goes, and the same command can run again.
        if made_here and not RunPaths(out_dir).last.exists():
            shutil.rmtree(out_dir, ignore_errors=True)
        raise
    finally:
        cleanup(info)


def _loop(run: _Run, sigterm: threading.Event, started: float) -> TrainResult:
    cfg = run.config.train
    progress = run.progress
    first_step = progress.step
    val_metrics: dict[str, float] = {}
    validated_at = -1

    def step_limit() -> str | None:
        """The reasons to stop that every rank reaches at the same step."""
        if cfg.max_steps is not None and progress.step >= cfg.max_steps:
            return "max_steps"
        if progress.step >= cfg.epochs * run.steps_per_epoch:
            return "finished"
        return None

    def stop_reason(check_time: bool = True) -> str | None:
        if sigterm.is_set():
            return "sigterm"
        limit = step_limit()
        if limit is not None:
            return limit
        if check_time and cfg.time_budget_s is not None and time.monotonic() - started >= cfg.time_budget_s:
            return "time_budget"
        return None

    def agreed(reason: str | None) -> str | None:
        """The same stop decision on every rank: the most urgent reason any rank has."""
        code = max_over_ranks(STOP_REASONS.index(reason) + 1 if reason else 0, run.info, run.device)
        return STOP_REASONS[code - 1] if code else None

    # At least one step runs, whatever the time budget, so that every call leaves a checkpoint.
    stop = agreed(stop_reason(check_time=False))
    budget = cfg.time_budget_s
    # Under a time budget alone the step count is no forecast: the bar counts steps and shows
    # the seconds used of the budget instead of an ETA for all the epochs' steps.
    bar = tqdm(total=run.total_steps if budget is None or cfg.max_steps is not None else None,
               initial=progress.step, unit="step", disable=not run.info.is_main, dynamic_ncols=True,
               desc=None if budget is None else f"train (budget {budget:g} s)")
    window_start, window_examples = time.monotonic(), 0
    outcome = None
    try:
        while stop is None:
            epoch, start_batch = divmod(progress.step, run.steps_per_epoch)
            run.train_set.set_epoch(epoch)
            run.sampler.set_epoch(epoch, start_batch)
            for batch in make_loader(run.train_set, run.sampler, run.config.data.num_workers, run.device.type == "cuda"):
                raise_batch_errors(batch)
                images = batch["images"].to(run.device, non_blocking=True)
                K = batch["K"].to(run.device, non_blocking=True)
                outcome = train_step(
                    run.step_depth_net, run.step_pose_net, run.optimizer, images, K, run.config, run.precision, run.info,
                    run.K_reference,
                )
                progress.step += 1
                bar.update(1)
                window_examples += images.shape[0] * run.info.world_size
                examples_per_s = None
                if progress.step % cfg.log_every == 0:
                    now = time.monotonic()
                    examples_per_s = window_examples / max(now - window_start, 1e-9)
                    window_start, window_examples = now, 0
                if run.info.is_main:
                    logged = run.record_step(outcome, list(batch["name"]), examples_per_s)
                    if logged is not None:
                        postfix = {"loss": f"{logged['loss']:.4f}"}
                        if examples_per_s is not None:  # None on a call's first step
                            postfix["ex_s"] = f"{examples_per_s:.1f}"
                        if budget is not None:
                            postfix["budget"] = f"{time.monotonic() - started:.0f}/{budget:g}s"
                        bar.set_postfix(postfix)
                if outcome.skipped is None:
                    run.update_ema()
                    progress.nonfinite_streak = 0
                else:
                    progress.nonfinite_streak += 1
                    if progress.nonfinite_streak >= cfg.max_nonfinite_steps:
                        raise TrainingDiverged(
                            f"stopped at step {progress.step}: {progress.nonfinite_streak} steps in a row had a "
                            f"non-finite {outcome.skipped} (last examples: {', '.join(batch['name'])}); "
                            f"see {run.paths.train_log}. Try a lower train.lr or set train.grad_clip_norm"
                        )
                if run.info.is_main:
                    if progress.step % run.steps_per_epoch == 0:
                        val_metrics = run.validate_and_record()
                        validated_at = progress.step
                    elif progress.step % cfg.checkpoint_every == 0:
                        run.save()
                    if cfg.keep_step_checkpoints and progress.step % cfg.checkpoint_every == 0:
                        save_checkpoint(run.paths.step_checkpoint(progress.step), run.state())
                if progress.step % run.steps_per_epoch == 0:
                    barrier(run.info)  # the other ranks wait while rank 0 validates
                if not run.info.enabled or progress.step % STOP_AGREEMENT_EVERY == 0 or step_limit():
                    stop = agreed(stop_reason())
                if stop is not None:
                    break
    finally:
        bar.close()
    if run.info.is_main:
        last_logged = progress.step % cfg.log_every == 0 or progress.step == first_step + 1
        if outcome is not None and outcome.skipped is None and not last_logged:
            run.log_losses(outcome)  # the last step, so that the log ends where the run did
        if stop == "sigterm":
            # Even before the first step, so that the message "checkpoint written" holds.
            run.save()
        elif progress.step > first_step and validated_at != progress.step:
            val_metrics = run.validate_and_record()
    barrier(run.info)
    return TrainResult(
        run_dir=run.paths.root,
        step=progress.step,
        stop_reason=stop,
        last_checkpoint=run.paths.last,
        best_checkpoint=run.paths.best if run.paths.best.is_file() else None,
        best_metric=run.best_metric,
        best_value=progress.best_value,
        val_metrics=val_metrics,
        collapse_warning=run.collapse,
    )
