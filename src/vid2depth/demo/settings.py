"""What `vid2depth demo` does, and the options that size its world: the settings, apart from the
pipeline that runs them, so that the command line builds its parser without importing torch."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from vid2depth.config import MOTION_MODELS

ABLATIONS: dict[str, dict] = {
    "All losses": {},
    "No ICP loss": {"icp_weight": 0.0},
    "No SSIM loss": {"use_ssim": False},
    "No principled masks": {"use_principled_masks": False},
}
"""The paper's Table 3 rows: each turns one component of the loss off."""

MOVING_ABLATIONS: dict[str, dict] = {
    "Paper's loss": {},
    "+ min-reprojection": {"min_reprojection": True},
    "+ auto-mask": {"automask": True},
    "+ both": {"min_reprojection": True, "automask": True},
    "+ both, masked 3D loss": {"min_reprojection": True, "automask": True, "icp_mask_moving": True},
    "+ both, margin 0.1": {"min_reprojection": True, "automask": True, "automask_margin": 0.1},
}
"""With moving objects, `ablation` trains these instead: monodepth2's options, and its auto-mask
with a margin that drops ties (see `vid2depth.losses.total`)."""


DEMO_STEPS = 700
"""Training steps per model of the default demo: about 7 minutes in all on 2 CPU cores in fp32."""

DEMO_STEP_S = 0.59
"""Seconds a default demo's training step takes on 2 CPU cores in fp32 (AMD EPYC Zen 3, AVX2),
for the help's forecast: 413 s for 700 steps in the README's run from a fresh clone."""

DEMO_OTHER_S = 15.0
"""Seconds a default demo spends on all but training (rendering, evaluation, report) on 2 CPU
cores: the same run's 428 s in all, less its 413 s of training."""


@dataclass(frozen=True)
class DemoSettings:
    """What the demo does; the defaults finish in about `expected_minutes()` minutes on 2 CPU cores."""

    out: Path = Path("demo_out")
    """Folder for the data, the runs and the report."""
    train_budget_s: float = 900.0
    """Wall-clock cap of training per model, in seconds: it stops a model before `max_steps` only
    on a machine much slower than 2 CPU cores, and the report then says so."""
    max_steps: int | None = DEMO_STEPS
    """Training steps per model (None: the time budget alone). A budget in steps gives the same
    figures on a fast and a slow or busy machine; one in seconds does not."""
    height: int | None = None
    """Frame height; None picks 64 on CPU and 128 on a GPU."""
    width: int | None = None
    """Frame width; None picks 208 on CPU and 416 on a GPU."""
    width_mult: float | None = None
    """Depth-network width multiplier; None picks 0.25 on CPU and 1.0 (the paper's) on a GPU. The
    pose network stays at full width: its forward pass is 5 % of a step here (0.025 of 0.547 s for
    the paper's network at 64x208, fp32, 2 threads of an AMD EPYC Zen 3,
    `benchmarks/bench_train_step.py --settings demo`; the vehicle recipe's affine-flow input adds to
    it)."""
    lr: float = 1e-3
    """Adam learning rate: five times the paper's 2e-4, because the demo trains for minutes, not
    20 epochs of KITTI (measured: at 2e-4 a 6-minute CPU run does not get past the constant)."""
    train_scenes: int = 10
    frames_per_scene: int = 60
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"
    """Precision of both networks in training and evaluation (see `vid2depth.precision`)."""
    ablation: bool = False
    """Train the paper's ablations (Table 3) on the same data and budget; with moving objects,
    the robust-loss rows of `MOVING_ABLATIONS` instead."""
    moving_objects: int = 0
    """Moving vehicles per street scene (`synth --moving-objects`); the report then scores moving
    and static pixels apart."""
    cross_domain: bool = False
    """Train on the hand-held park world and test on the street world (the bike-to-KITTI analogue)."""
    finetune: bool = False
    """The paper's CS+K protocol: pre-train on the park world, fine-tune on the street world (each
    for the budget), against street-only training for both budgets together and for one alone."""
    workers: int = 2
    """Processes that render scenes in parallel."""
    learn_intrinsics: bool = False
    """Train every model with `model.learn_intrinsics` (the world's exact intrinsics then go unused;
    `vid2depth intrinsics --checkpoint` on a run's checkpoint prints what it learned)."""
    motion_model: str = "vehicle"
    """The ego-motion recipe of the models trained on the street (a car's camera): "vehicle",
    `vid2depth.config.VEHICLE` (motions along the arcs a car drives, the rotation measured from the
    image's affine motion; docs/findings.md), or "free", the paper's network and losses.
    `--cross-domain` and `--finetune` train on the hand-held park world too, and keep the paper's
    for every model, so that their models compare and fine-tune alike."""

    def expected_minutes(self) -> float:
        """Wall-clock minutes of the whole demo on 2 CPU cores in fp32: every model's steps (or
        its time cap, if that comes first) plus the rest."""
        # --finetune: park, fine-tuning, street for two budgets, street for one.
        budgets = len(ABLATIONS) if self.ablation else 5 if self.finetune else 1
        per_model = self.train_budget_s if self.max_steps is None else min(self.max_steps * DEMO_STEP_S,
                                                                            self.train_budget_s)
        return (budgets * per_model + DEMO_OTHER_S) / 60.0

    def __post_init__(self) -> None:
        if not self.train_budget_s > 0:
            raise ValueError(f"training budget must be > 0 seconds, got {self.train_budget_s}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"--steps must be >= 1 (0 on the command line: the time budget alone), got {self.max_steps}")
        if self.train_scenes < 1 or self.frames_per_scene < 8:
            raise ValueError(
                f"need >= 1 training scene of >= 8 frames, got {self.train_scenes} x {self.frames_per_scene}"
            )
        if sum((self.ablation, self.cross_domain, self.finetune)) > 1:
            raise ValueError("choose one of --ablation, --cross-domain and --finetune")
        if self.moving_objects < 0:
            raise ValueError(f"--moving-objects must be >= 0, got {self.moving_objects}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"--motion-model must be one of {MOTION_MODELS}, got {self.motion_model!r}")

    def resolved(self) -> "DemoSettings":
        """Fill the device-dependent defaults."""
        import torch

        gpu = self.device.startswith("cuda") or (self.device == "auto" and torch.cuda.is_available())
        return dataclasses.replace(
            self,
            height=self.height or (128 if gpu else 64),
            width=self.width or (416 if gpu else 208),
            width_mult=self.width_mult or (1.0 if gpu else 0.25),
        )


def add_world_arguments(parser: argparse.ArgumentParser, scenes: int | None = None) -> None:
    """The options that size the demo's world and its depth network: --height, --width,
    --width-mult, --scenes and --frames, shared by `vid2depth demo` and the scripts and benchmarks
    that train on that world (a tiny world makes their smoke tests quick); `world_settings` reads
    them back. `scenes` is the default number of training scenes (None: the demo's)."""
    defaults = DemoSettings()
    scenes = defaults.train_scenes if scenes is None else scenes
    parser.add_argument("--height", type=int, default=None, help="frame height (default: 64 on CPU, 128 on GPU)")
    parser.add_argument("--width", type=int, default=None, help="frame width (default: 208 on CPU, 416 on GPU)")
    parser.add_argument("--width-mult", type=float, default=None,
                        help="depth-network width multiplier (default: 0.25 on CPU, 1.0 on GPU; the pose network stays at full width)")
    parser.add_argument("--scenes", type=int, default=scenes, help=f"training scenes (default: {scenes})")
    parser.add_argument("--frames", type=int, default=defaults.frames_per_scene,
                        help=f"frames per scene (default: {defaults.frames_per_scene})")


def world_settings(args: argparse.Namespace) -> dict:
    """The `DemoSettings` fields of the options that `add_world_arguments` added."""
    return dict(height=args.height, width=args.width, width_mult=args.width_mult, train_scenes=args.scenes,
                frames_per_scene=args.frames)
