"""Does a recipe transfer? Train on some worlds of the eval family, test on others (issue #36).

Not part of `make bench` (it trains tens of models; docs/transfer.md gives the real command and
its wall time). For each named recipe (`RECIPES`) and each training source it trains one model
per training seed and scores it on held-out worlds of the family (docs/worlds.md):

- family: the worlds `--train-worlds` (one dataset folder each, all in `data.roots`), tested on
  the worlds `--test-worlds`, which no run trains on;
- demo: the demo's street world (`vid2depth.demo.pipeline.world_dataset`) with as many training
  scenes as the family's worlds have together, tested on the same family worlds.
- own (`--train-on own`, not in the default): for each test world a model of its own, trained on
  that world's own other drives (the same camera and car, as many scenes as the family's worlds
  have together) and tested on its test scene.

Every run starts from the demo's config (`pipeline.experiment_config`: lr 1e-3, normalised
smoothness, the depth network's width) with the paper's network and losses, then the recipe's
overrides, then the stop rule: equal wall-clock (`--budget SECONDS`) or equal steps (`--steps N`),
or both, each a run of its own. A run trains in a subprocess, `python -m vid2depth train`, with
`OMP_NUM_THREADS` = cores / `--jobs`, `--jobs` at a time; it records its steps and seconds (the
subprocess's wall clock, start-up included). Each run's chosen checkpoint (`best.pt`, else
`last.pt`, as the demo's) is scored on the one test scene of every test world as the demo scores
its test scene (`pipeline.evaluate_test_scene`): depth Abs Rel and δ<1.25, median-scaled per
image, 80 m cap, and with traffic (`--moving-objects N`) the moving pixels' Abs Rel too; the Abs
Rel divided by that of a constant depth map on the same frames (the score of a depth network that
has learned nothing, median-scaled as every prediction: 1.0 means no depth was learned); snippet
ATE (SfMLearner, 3-frame snippets) divided by that sequence's constant-motion baseline: the mean
training motion of the run's training worlds chained over each snippet (the paper's "Mean
Odom.", the demo's `mean_motion_snippets`), and, as an optimistic second baseline, the test
sequence's own mean motion. A run's figures average its test worlds; the tables give mean ± std
(sample std) over the seeds.

Each run writes RUN/trained.json when it has trained and RUN/result.json when it has been scored;
a benchmark killed and started again skips what is done (an unfinished training starts over:
its time budget would otherwise restart; a run scored on other test worlds than `--test-worlds`
is scored again, and one whose recipe has changed since it trained, trained again; a result.json
from before the constant depth map's ratio gets it from its stored Abs Rel). `--evaluate-only`
scores every trained run again and trains nothing (a run of a changed recipe is left out). Writes
OUT/transfer.json (every run and the means) and OUT/transfer.md (one table for equal time, one for
equal steps).

    .venv/bin/python benchmarks/transfer.py --budget 600 --steps 700 [--out runs/transfer]
        [--recipes paper,vehicle,hand-held,moving-objects,learned-intrinsics] [--train-on family,demo[,own]]
        [--train-worlds 0,1,2] [--test-worlds 10,11,12] [--seeds 0,1,2] [--jobs 2] [--moving-objects 0]
        [--evaluate-only] [--height 64 --width 208 --width-mult 0.25 --scenes 3 --frames 60]

`--scenes` and `--frames` are per world: each training world renders `--scenes` training scenes
and one validation scene, each test world one test scene (and the one training and one
validation scene that every dataset holds). The size options default to the demo's CPU world.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vid2depth.config import HAND_HELD, VEHICLE, Config, config_to_yaml
from vid2depth.data.synthetic import FamilySettings, family_settings, generate_family_dataset
from vid2depth.demo import pipeline
from vid2depth.demo.pipeline import DemoSettings, Experiment
from vid2depth.eval.depth import evaluate_depth_arrays
from vid2depth.eval.pose import ate_over_snippets, invert_rigid, snippet_starts, travel_direction_deg, vehicle_floors
from vid2depth.fileio import atomic_write
from vid2depth.precision import cpu_description
from vid2depth.training.checkpoint import load_checkpoint

SEQ_LENGTH = 3
"""Frames per ATE snippet and per training example (the demo's)."""
CAP = f"{pipeline.MAX_DEPTH:g}"
"""The depth cap's key in `evaluate_depth_arrays`' results."""

MOVING_RECIPE = "+ both, margin 0.1"
"""The demo's moving-objects row that the "moving-objects" recipe trains (`pipeline.MOVING_ABLATIONS`)."""
RECIPES: dict[str, tuple[str, ...]] = {
    "paper": (),
    "vehicle": VEHICLE,
    "hand-held": HAND_HELD,
    "moving-objects": tuple(f"loss.{field}={json.dumps(value)}"
                            for field, value in pipeline.MOVING_ABLATIONS[MOVING_RECIPE].items()),
    "learned-intrinsics": ("model.learn_intrinsics=true",),
}
"""Each recipe's overrides of the paper's config: `vid2depth train --vehicle`, `--hand-held` and
`--learn-intrinsics`, and monodepth2's min-reprojection with the auto-mask that drops ties."""
VEHICLE_PRIORS = ("model.constant_speed=true", "model.travel_offset=vertical")
"""The two priors of the vehicle recipe that are exactly true in the demo's world: one speed per
snippet, and a translation tilted by the body's pitch (issue #36, item 3)."""
MOUNT = ("model.learn_mount=true", "model.mount_axes=vertical")
"""The vehicle recipe's learned vertical angle of travel off the chord for all the data (a camera
pitched on its car)."""
PHOTOMETRIC = ("loss.ssim_weight=0.85", "loss.reconstruction_weight=0.15")
"""The vehicle recipe's photometric weights (monodepth2's), in place of the paper's 0.85 L1 and 0.15 SSIM."""
SMOOTHNESS = ("loss.smoothness_weight=0.01",)
"""The vehicle recipe's weaker smoothness, in place of the paper's 0.05."""
VEHICLE_LOSS = ("loss.normalize_smoothness=true", *PHOTOMETRIC, *SMOOTHNESS)
"""The vehicle recipe's loss: `PHOTOMETRIC` and `SMOOTHNESS` on mean-normalised disparity (which
the benchmark's demo settings normalise anyway)."""
FREE_MOTION_DROPS = ("model.motion_model=vehicle", *VEHICLE_PRIORS, *MOUNT)
"""What the vehicle recipe has that only acts with its motion model: the model itself, its two
priors and its mount; without them the translation is free (six components, the paper's)."""
ABLATIONS: dict[str, tuple[str, ...]] = {
    "vehicle-no-mount": tuple(o for o in VEHICLE if o not in MOUNT),
    "vehicle-no-priors": tuple(o for o in VEHICLE if o not in MOUNT + VEHICLE_PRIORS),
    "paper-no-pose-bn": ("model.pose_norm=none",),
    "vehicle-both-mount": (*VEHICLE, "model.mount_axes=both"),
    "vehicle-paper-loss": tuple(o for o in VEHICLE if o not in VEHICLE_LOSS),
    "vehicle-paper-photometric": tuple(o for o in VEHICLE if o not in PHOTOMETRIC),
    "vehicle-paper-smoothness": tuple(o for o in VEHICLE if o not in SMOOTHNESS),
    "paper-vehicle-loss": VEHICLE_LOSS,
    "vehicle-free-motion": tuple(o for o in VEHICLE if o not in FREE_MOTION_DROPS),
    "vehicle-moving-objects": (*VEHICLE, *RECIPES["moving-objects"]),
}
"""Variants that test one suspect each (issue #36, items 3 and 4); run only when `--recipes` names
them: the vehicle recipe without its learned mount, and without the mount and its two priors as
well; the paper's without the pose network's batch norm (SfmLearner's pose network has none); and
the vehicle recipe with both the mount's angles (`model.mount_axes=both`: its sideways one too);
and the vehicle recipe with the paper's loss weights (the recipe until 2026-12-25), with the
paper's photometric weights alone, and with the paper's smoothness weight alone; the paper's
recipe with the vehicle recipe's loss weights; and the vehicle recipe with a free motion (its pose
input, rotation-consistency loss, moving average and loss weights kept); and the moving-objects
recipe's losses on top of the vehicle recipe (what a driving video with traffic would train)."""
DEFAULT_RECIPES = tuple(RECIPES)
RECIPES.update(ABLATIONS)
SOURCES = ("family", "demo", "own")
"""Where a run trains: the family's training worlds, the demo's street world, or each test world's
own training drives ("own": one model per test world, the same camera and car on other streets)."""
DEFAULT_SOURCES = ("family", "demo")
"""The sources of issue #36's protocol: held-out worlds, with cameras that no run trained on."""
METRICS = ("abs_rel", "abs_rel_ratio", "a1", "ate_ratio", "ate_own_ratio", "moving_abs_rel")
"""A run's figures, averaged over its test worlds, and then over the seeds."""


@dataclass(frozen=True)
class StopRule:
    """When a run stops: after `value` steps ("steps") or `value` seconds ("budget")."""

    kind: str
    value: float

    @property
    def slug(self) -> str:
        return f"{int(self.value)}steps" if self.kind == "steps" else f"{self.value:g}s"

    @property
    def title(self) -> str:
        return f"Equal steps: {int(self.value)} per run" if self.kind == "steps" else \
            f"Equal wall-clock: {self.value:g} s per run"

    def overrides(self) -> list[str]:
        if self.kind == "steps":
            return [f"train.max_steps={int(self.value)}", "train.time_budget_s=null"]
        return [f"train.time_budget_s={self.value}", "train.max_steps=null"]


@dataclass(frozen=True)
class Run:
    """One trained model of the benchmark."""

    recipe: str
    source: str
    """"family", "demo" or "own" (`SOURCES`)."""
    data: str
    """Its training data in a folder name: the family's worlds, the demo world's scenes or the test world's own."""
    seed: int
    rule: StopRule
    own_world: int | None = None
    """With source "own": the test world whose own training drives it trains on, and the only one it is tested on."""

    @property
    def key(self) -> str:
        """The run's folder name and its key in transfer.json."""
        return f"{self.recipe}_{self.data}_seed{self.seed}_{self.rule.slug}"


def _seeds(text: str, option: str, parser: argparse.ArgumentParser) -> list[int]:
    try:
        seeds = [int(seed) for seed in text.split(",") if seed.strip()]
    except ValueError:
        parser.error(f"{option}: expected comma-separated integers, got {text!r}")
    if not seeds or any(seed < 0 for seed in seeds) or len(set(seeds)) != len(seeds):
        parser.error(f"{option}: give distinct non-negative integers, got {text!r}")
    return seeds


def _names(text: str, option: str, choices: Sequence[str], parser: argparse.ArgumentParser) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in choices]
    if not names or unknown:
        parser.error(f"{option}: choose from {','.join(choices)}, got {text!r}")
    return names


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/transfer"),
                        help="folder for the worlds, the runs and the tables (default runs/transfer)")
    parser.add_argument("--recipes", default=",".join(DEFAULT_RECIPES),
                        help=f"comma-separated recipes out of {','.join(RECIPES)} "
                             f"(default: {','.join(DEFAULT_RECIPES)})")
    parser.add_argument("--train-on", default=",".join(DEFAULT_SOURCES),
                        help="comma-separated training sources: family (the --train-worlds), demo (the demo's "
                        "street world), own (for each test world a model of its own, trained on that world's own "
                        "training drives: the same camera, other streets) (default: family,demo)")
    parser.add_argument("--train-worlds", default="0,1,2", help="seeds of the family's training worlds (default 0,1,2)")
    parser.add_argument("--test-worlds", default="10,11,12",
                        help="seeds of the family's held-out test worlds (default 10,11,12)")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds (train.seed) of every recipe (default 0,1,2)")
    parser.add_argument("--budget", type=float, default=None, help="equal wall-clock: seconds of training per run")
    parser.add_argument("--steps", type=int, default=None, help="equal steps: training steps per run")
    parser.add_argument("--moving-objects", type=int, default=0,
                        help="moving vehicles per scene in every world (default 0: static worlds); the tables then "
                        "add the moving pixels' Abs Rel")
    parser.add_argument("--jobs", type=int, default=2,
                        help="runs trained side by side, each with OMP_NUM_THREADS = cores / jobs (default 2)")
    parser.add_argument("--evaluate-only", action="store_true",
                        help="score the runs already trained again and rewrite the tables; train nothing")
    pipeline.add_world_arguments(parser, scenes=3)
    args = parser.parse_args(argv)
    args.recipes = _names(args.recipes, "--recipes", tuple(RECIPES), parser)
    args.train_on = _names(args.train_on, "--train-on", SOURCES, parser)
    args.train_worlds = _seeds(args.train_worlds, "--train-worlds", parser)
    args.test_worlds = _seeds(args.test_worlds, "--test-worlds", parser)
    args.seeds = _seeds(args.seeds, "--seeds", parser)
    shared = set(args.train_worlds) & set(args.test_worlds)
    if shared:
        parser.error(f"--train-worlds and --test-worlds share {sorted(shared)}: a test world must be held out")
    if args.budget is None and args.steps is None:
        parser.error("give --budget SECONDS, --steps N or both (each is a set of runs of its own)")
    if args.budget is not None and not args.budget > 0:
        parser.error(f"--budget must be > 0, got {args.budget}")
    if args.steps is not None and args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.moving_objects < 0:
        parser.error(f"--moving-objects must be >= 0, got {args.moving_objects}")
    return args


def demo_settings(args: argparse.Namespace) -> DemoSettings:
    """The demo's settings behind every run: its world (seed 0) with one training scene per
    scene of the family's training worlds together, the world's size, the paper's network."""
    world = pipeline.world_settings(args)
    world["train_scenes"] *= len(args.train_worlds)
    return DemoSettings(out=args.out, device="cpu", workers=args.jobs, seed=0, motion_model="free",
                        moving_objects=args.moving_objects, **world).resolved()


def family_world(settings: DemoSettings, seed: int, role: str, scenes: int) -> Path:
    """World `seed` of the eval family at the benchmark's size, rendered into OUT/data (or reused):
    for `role` "train" `scenes` training scenes and a validation scene; for "test" one test scene
    (and the training and validation scene that every dataset holds); for "own" (a test world's
    own training data) `scenes` training scenes, a validation scene and the same test scene as
    "test" (a scene's seed is its world's, its split and its index)."""
    name = f"eval_{seed:03d}_{settings.height}x{settings.width}_{settings.frames_per_scene}f"
    name += {"train": f"_{scenes}train", "test": "_test", "own": f"_{scenes}train_test"}[role]
    name += f"_moving{settings.moving_objects}" if settings.moving_objects else ""
    root = Path(settings.out) / "data" / name
    generate_family_dataset(
        root, FamilySettings(family_settings(seed), settings.height, settings.width, settings.moving_objects),
        num_scenes=1 if role == "test" else scenes, frames_per_scene=settings.frames_per_scene,
        num_val_scenes=1, num_test_scenes=0 if role == "train" else 1, workers=settings.workers,
    )
    return root


def own_mean_motion_snippets(poses: np.ndarray) -> np.ndarray:
    """`(S, SEQ_LENGTH, 4, 4)` as `pipeline.mean_motion_snippets`, from the mean step of the
    sequence `poses` `(N, 4, 4)` itself: a baseline that knows the test sequence's mean speed."""
    steps = [(invert_rigid(poses[k]) @ poses[k + 1])[:3, 3] for k in range(len(poses) - 1)]
    snippet = np.repeat(np.eye(4)[None], SEQ_LENGTH, axis=0)
    snippet[:, :3, 3] = np.arange(SEQ_LENGTH)[:, None] * np.mean(steps, axis=0)
    return np.repeat(snippet[None], len(snippet_starts(len(poses), SEQ_LENGTH)), axis=0)


def constant_depth_scores(gts: Sequence[np.ndarray]) -> dict[str, float]:
    """Abs Rel and δ<1.25 of a constant depth map on the ground truths `gts` `(H, W)`, scored as
    every prediction is (median-scaled per image, so the constant becomes each image's median
    ground truth; dense ground truth, the 80 m cap): what a depth network scores that has learned
    nothing."""
    depth = evaluate_depth_arrays(list(gts), [np.ones_like(gt) for gt in gts], (pipeline.MAX_DEPTH,), crop=None)
    return {name: depth["caps"][CAP][name] for name in ("abs_rel", "a1")}


def read_test_drives(test_roots: dict[int, Path]) -> tuple[dict[int, np.ndarray], dict[str, dict]]:
    """Per test world, read once: the ground-truth poses `(N, 4, 4)` of its test scene, and
    `constant_depth_scores` of its ground-truth depth (keyed by the world's seed as a string)."""
    poses, constant = {}, {}
    for seed, root in test_roots.items():
        _, gts, sequences = pipeline.held_out_frames(root)
        poses[seed], constant[str(seed)] = sequences[0].poses, constant_depth_scores(gts)
    return poses, constant


def baselines(train_roots: Sequence[Path], test_poses: dict[int, np.ndarray]) -> dict[str, dict]:
    """Per test world, the snippet ATE (SfMLearner) of its test sequence's (`test_poses`) constant-motion
    baselines: "train_motion", the mean step of the training worlds `train_roots` chained, and
    "own_motion", the test sequence's own mean step.

    The mean over the roots of their `mean_motion_snippets` is the mean step of all their training
    frames chained, as long as every root has as many training steps as the others (the
    benchmark's family worlds all have `--scenes` x `--frames`; the demo's world is alone)."""
    result = {}
    for seed, poses in test_poses.items():
        train_motion = np.mean([pipeline.mean_motion_snippets(r, len(poses), SEQ_LENGTH) for r in train_roots], axis=0)
        result[str(seed)] = {
            "train_motion": ate_over_snippets(poses, train_motion)["ate_sfmlearner"]["mean"],
            "own_motion": ate_over_snippets(poses, own_mean_motion_snippets(poses))["ate_sfmlearner"]["mean"],
        }
    return result


def drive_floors(test_poses: dict[int, np.ndarray]) -> dict[str, dict]:
    """Per test world, what its test drive asks of an ego-motion model: the mean direction of travel
    in the camera's frame (`travel_direction_deg`: yaw right, pitch up, degrees; the camera's mount
    on its car, averaged with the drive's bends) and `vehicle_floors`, the ATE (SfMLearner) that
    the vehicle motion model would score with exact rotations and step lengths, with its chord
    along the optical axis, tilted by the vertical offset (`model.travel_offset=vertical`), or by
    a sideways one too."""
    result = {}
    for seed, poses in test_poses.items():
        result[str(seed)] = {"travel_direction_deg": travel_direction_deg(poses),
                             "vehicle_floors": vehicle_floors(poses, SEQ_LENGTH)}
    return result


def run_config(settings: DemoSettings, run: Run, train_roots: Sequence[Path]) -> Config:
    """The run's training config: the demo's with the paper's network on `train_roots`, the
    recipe's overrides, the seed and the stop rule."""
    config = pipeline.experiment_config(settings, Experiment(train_roots[0], run.source))
    roots = tuple(str(Path(root).resolve()) for root in train_roots)
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, roots=roots))
    return config.with_overrides([*RECIPES[run.recipe], f"train.seed={run.seed}", *run.rule.overrides(),
                                  "train.image_log_every=0"])


def train_run(config: Config, run_dir: Path, threads: int) -> dict:
    """Train `config` into `run_dir` (anew) in a subprocess of `vid2depth train` with `threads`
    threads until its stop rule; its steps and seconds, also written to RUN/trained.json."""
    shutil.rmtree(run_dir, ignore_errors=True)  # an unfinished run starts over (module doc)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    config_path = run_dir.with_name(run_dir.name + ".yaml")
    config_path.write_text(config_to_yaml(config))
    log = run_dir.with_name(run_dir.name + ".log")
    command = [sys.executable, "-m", "vid2depth", "train", "--config", str(config_path), "--out", str(run_dir)]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    started = time.monotonic()
    with open(log, "wb") as handle:
        done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env)
    seconds = time.monotonic() - started
    if done.returncode != 0:
        raise RuntimeError(f"{run_dir.name}: vid2depth train failed with exit code {done.returncode}; see {log}")
    steps = int(load_checkpoint(run_dir / "checkpoints" / "last.pt")["step"])
    budget, max_steps = config.train.time_budget_s, config.train.max_steps
    if (steps < max_steps) if max_steps is not None else (seconds < budget):
        # A SIGTERM stops `vid2depth train` early with exit code 0: not a finished run.
        raise RuntimeError(f"{run_dir.name}: stopped early, at step {steps} after {seconds:.0f} s; see {log}")
    trained = {"steps": steps, "train_s": seconds, "threads": threads}
    _write_json(run_dir / "trained.json", trained)
    return trained


def score_run(run_dir: Path, test_roots: dict[int, Path], baseline: dict[str, dict], constant: dict[str, dict],
              precision: str) -> dict:
    """The run's chosen checkpoint on the test scene of every test world (module doc), with the ATE
    over the constant-motion `baseline` and the Abs Rel over the `constant` depth map's, and the
    figures averaged over the test worlds."""
    per_world = {}
    for seed, root in test_roots.items():
        scored = pipeline.evaluate_test_scene(run_dir, root, "cpu", precision)
        depth = scored["depth"]["caps"][CAP]
        ate = scored["pose"]["ate_sfmlearner"]["mean"]
        base = baseline[str(seed)]
        per_world[str(seed)] = {
            "checkpoint": Path(scored["checkpoint"]).name, "depth": depth, "pose": scored["pose"],
            "abs_rel": depth["abs_rel"], "a1": depth["a1"], "constant_abs_rel": constant[str(seed)]["abs_rel"],
            "abs_rel_ratio": depth["abs_rel"] / constant[str(seed)]["abs_rel"],
            "moving_abs_rel": depth["regions"]["moving"]["abs_rel"] if "regions" in depth else None,
            "ate": ate, "baseline_ate": base["train_motion"], "ate_ratio": ate / base["train_motion"],
            "own_baseline_ate": base["own_motion"], "ate_own_ratio": ate / base["own_motion"],
        }
    return {"test": per_world, "mean": world_means(per_world)}


def world_means(per_world: dict[str, dict]) -> dict[str, float]:
    """Each of `METRICS` that every test world of a run has, averaged over them."""
    return {name: float(np.mean([w[name] for w in per_world.values()]))
            for name in METRICS if all(w.get(name) is not None for w in per_world.values())}


def with_constant_depth(result: dict, constant: dict[str, dict]) -> dict:
    """`result` (a result.json scored before the Abs Rel over a constant depth map was) with that
    ratio added from its stored Abs Rel, without scoring the run again; a result that has it as it is."""
    if "abs_rel_ratio" in result["mean"]:
        return result
    per_world = {seed: {**world, "constant_abs_rel": constant[seed]["abs_rel"],
                        "abs_rel_ratio": world["abs_rel"] / constant[seed]["abs_rel"]}
                 for seed, world in result["test"].items()}
    return {**result, "test": per_world, "mean": world_means(per_world)}


def mean_std(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (ddof 1) of `values`; None for the std of one value."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else None


def aggregate(results: Sequence[dict]) -> list[dict]:
    """One row per (stop rule, recipe, source) of the run `results` (result.json's), in the
    order met: the seeds, and mean and std over them of the steps, the seconds and every metric
    that all its runs have. Runs of one seed with the "own" source (one per test world) count as
    one, the mean of theirs."""
    by_seed: dict[tuple, list[dict]] = {}
    for result in results:
        by_seed.setdefault((result["rule"], result["recipe"], result["source"], result["seed"]), []).append(result)
    groups: dict[tuple, list[dict]] = {}
    for (rule, recipe, source, seed), runs in by_seed.items():
        # A seed of the "own" source is one model per test world: its figures are their mean.
        merged = runs[0] if len(runs) == 1 else {
            "seed": seed, "trained": {name: float(np.mean([r["trained"][name] for r in runs])) for name in ("steps", "train_s")},
            "mean": {name: float(np.mean([r["mean"][name] for r in runs])) for name in METRICS
                     if all(name in r["mean"] for r in runs)}}
        groups.setdefault((rule, recipe, source), []).append(merged)
    rows = []
    for (rule, recipe, source), runs in groups.items():
        row = {"rule": rule, "recipe": recipe, "source": source, "seeds": [r["seed"] for r in runs]}
        for name in ("steps", "train_s"):
            row[name] = mean_std([r["trained"][name] for r in runs])
        for name in METRICS:
            if all(name in r["mean"] for r in runs):
                row[name] = mean_std([r["mean"][name] for r in runs])
        rows.append(row)
    return rows


def _pm(value: tuple[float, float | None], digits: int) -> str:
    mean, std = value
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if std is not None else f"{mean:.{digits}f}"


def table(rows: Sequence[dict], sources: dict[str, str]) -> str:
    """The Markdown table of `aggregate` rows of one stop rule; `sources` labels each source."""
    moving = any("moving_abs_rel" in row for row in rows)
    head = ["Recipe", "Trained on", "Seeds", "Steps", "Train s", "Abs Rel" + (" (whole image)" if moving else ""),
            "Abs Rel ÷ constant depth", "δ<1.25", "ATE ÷ constant motion",
            "ATE ÷ own mean motion (optimistic)"] + (["Abs Rel, moving pixels"] if moving else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["recipe"], sources[row["source"]], str(len(row["seeds"])), f"{row['steps'][0]:.0f}",
                 f"{row['train_s'][0]:.0f}", _pm(row["abs_rel"], 3), _pm(row["abs_rel_ratio"], 2),
                 _pm(row["a1"], 3), _pm(row["ate_ratio"], 2),
                 _pm(row["ate_own_ratio"], 2)]
        if moving:
            cells.append(_pm(row["moving_abs_rel"], 3) if "moving_abs_rel" in row else "–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown(args: argparse.Namespace, settings: DemoSettings, rules: Sequence[StopRule], rows: Sequence[dict],
             baseline: dict[str, dict], constant: dict[str, dict], sequences: dict[str, dict], threads: int) -> str:
    """transfer.md: the protocol, one table per stop rule, the baselines' ATE and the constant depth map's scores."""
    family = ",".join(map(str, args.train_worlds))
    sources = {"family": f"family worlds {family}", "demo": "the demo's street", "own": "each test world's own drives"}
    moving = f", {settings.moving_objects} moving vehicles per scene" if settings.moving_objects else ""
    trained_on = {"family": f"the family's worlds {family} ({args.scenes} training scene(s) × {args.frames} frames "
                            "each)",
                  "demo": f"the demo's street world ({settings.train_scenes} training scenes × {args.frames} frames)",
                  "own": f"each test world's own other drives (one model per test world, {own_scenes(args)} training "
                         f"scenes × {args.frames} frames)"}
    text = [
        "# Transfer to held-out worlds of the eval family",
        "",
        f"Trained on {' or on '.join(trained_on[source] for source in args.train_on)}; tested on the test scene of "
        f"each of the family's worlds {','.join(map(str, args.test_worlds))}; {settings.height}×{settings.width}, "
        f"depth-network width {settings.width_mult}{moving}; {cpu_description()}, {args.jobs} run(s) side by side "
        f"with {threads} thread(s) each. Depth median-scaled per image, {CAP} m cap, and divided by a constant "
        "depth map's Abs Rel on the same frames (1.0: no depth learned); ATE (SfMLearner, "
        f"{SEQ_LENGTH}-frame snippets) divided by the test sequence's constant-motion baseline (the mean training "
        "motion chained) and by its own mean motion (an optimistic baseline that knows the test sequence's speed); "
        "mean ± std over the seeds (benchmarks/transfer.py, docs/transfer.md).",
    ]
    for rule in rules:
        chosen = [row for row in rows if row["rule"] == rule.slug]
        if chosen:
            text += ["", f"## {rule.title}", "", table(chosen, sources).rstrip()]
    text += ["", "## Baselines on each test sequence: constant motion and a constant depth map", "",
             "ATE of constant motion, and the depth scores of a constant depth map (median-scaled: each image's "
             "median ground truth), which a depth network that has learned nothing scores.", "",
             "| Test world | " + " | ".join(f"ATE, mean motion of {sources[s]}" for s in baseline)
             + " | ATE, own mean motion | constant depth: Abs Rel | δ<1.25 |",
             "|---|" + "---|" * (len(baseline) + 3)]
    for seed in map(str, args.test_worlds):
        first = next(iter(baseline.values()))[seed]
        text.append(f"| {seed} | " + " | ".join(f"{b[seed]['train_motion']:.4f}" for b in baseline.values())
                    + f" | {first['own_motion']:.4f} | {constant[seed]['abs_rel']:.3f} | {constant[seed]['a1']:.3f} |")
    text += ["", "## What each test drive asks of the vehicle model", "",
             "The mean direction of travel in the camera's frame (yaw right, pitch up: how the camera sits on its "
             "car), and the ATE of the vehicle motion model with exact rotations and step lengths, its chord along "
             "the optical axis (no offset), tilted by the vertical offset (`model.travel_offset=vertical`) or by a "
             "sideways one too (not in the model). A learned model's ATE cannot go below its offset's floor but "
             "by chance.", "",
             "| Test world | travel yaw, pitch (°) | floor: no offset | vertical offset | both offsets |",
             "|---|---|---|---|---|"]
    for seed in map(str, args.test_worlds):
        (yaw, pitch), floors = sequences[seed]["travel_direction_deg"], sequences[seed]["vehicle_floors"]
        text.append(f"| {seed} | {yaw:+.2f}, {pitch:+.2f} | {floors['none']:.4f} | {floors['vertical']:.4f} | "
                    f"{floors['both']:.4f} |")
    return "\n".join(text) + "\n"


def own_scenes(args: argparse.Namespace) -> int:
    """Training scenes of a test world's own data (source "own"): as many as the family's training
    worlds have together, so that every source trains on as many frames."""
    return args.scenes * len(args.train_worlds)


def _write_json(path: Path, value: dict) -> None:
    text = json.dumps(value, indent=1) + "\n"
    atomic_write(path, lambda handle: handle.write(text.encode()))


def _read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(sys.argv[1:] if argv is None else argv)
    settings = demo_settings(args)
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    torch.set_num_threads(threads)  # the scoring, in this process beside the trainings
    started = time.monotonic()
    test_roots = {seed: family_world(settings, seed, "test", 1) for seed in args.test_worlds}
    train_roots = {}
    if "family" in args.train_on:
        train_roots["family"] = [family_world(settings, seed, "train", args.scenes) for seed in args.train_worlds]
    if "demo" in args.train_on:
        train_roots["demo"] = [pipeline.world_dataset(settings, "street", "drive")]
    poses, constant = read_test_drives(test_roots)
    baseline = {source: baselines(roots, poses) for source, roots in train_roots.items()}
    own_roots = {}
    if "own" in args.train_on:
        own_roots = {seed: family_world(settings, seed, "own", own_scenes(args)) for seed in args.test_worlds}
        # Each test world's constant motion is the mean motion of its own training drives.
        baseline["own"] = {str(seed): baselines([root], {seed: poses[seed]})[str(seed)]
                           for seed, root in own_roots.items()}
    sequences = drive_floors(poses)
    print(f"worlds ready in {time.monotonic() - started:.0f} s", flush=True)

    rules = [StopRule(kind, value) for kind, value in (("budget", args.budget), ("steps", args.steps))
             if value is not None]
    data = {"family": "family-" + "-".join(map(str, args.train_worlds)),
            "demo": f"demo-{settings.train_scenes}scenes"}
    # Seed by seed, so that a benchmark stopped part-way has every recipe at its first seeds.
    runs = [run for rule in rules for seed in args.seeds for recipe in args.recipes for source in args.train_on
            for run in ([Run(recipe, source, f"own-{world}", seed, rule, world) for world in args.test_worlds]
                        if source == "own" else [Run(recipe, source, data[source], seed, rule)])]
    size = f"{settings.height}x{settings.width}_w{settings.width_mult:g}_{args.scenes}x{args.frames}"
    size += f"_moving{args.moving_objects}" if args.moving_objects else ""
    runs_dir = args.out / "runs" / size
    trained_now: list[str] = []

    def do(run: Run) -> dict | None:
        run_dir = runs_dir / run.key
        tested_on = [run.own_world] if run.source == "own" else args.test_worlds
        result = _read_json(run_dir / "result.json")
        if result is not None and result["overrides"] != list(RECIPES[run.recipe]):
            # The recipe changed since this run trained: its figures are another recipe's.
            print(f"{run.key}: trained with {result['overrides']}, not the recipe's {list(RECIPES[run.recipe])}; "
                  + ("left out" if args.evaluate_only else "training again"), flush=True)
            if args.evaluate_only:
                return None
            result = None
            (run_dir / "trained.json").unlink(missing_ok=True)
        if result is not None and result["test_worlds"] == tested_on and not args.evaluate_only:
            completed = with_constant_depth(result, constant)
            if completed is not result:
                _write_json(run_dir / "result.json", completed)
            return completed
        trained = _read_json(run_dir / "trained.json")
        if trained is None:
            if args.evaluate_only:
                print(f"{run.key}: not trained, left out", flush=True)
                return None
            print(f"{run.key}: training ({run_dir}.log)", flush=True)
            roots = [own_roots[run.own_world]] if run.source == "own" else train_roots[run.source]
            trained = train_run(run_config(settings, run, roots), run_dir, threads)
            trained_now.append(run.key)
        result = {"key": run.key, "recipe": run.recipe, "source": run.source, "seed": run.seed, "rule": run.rule.slug,
                  "overrides": list(RECIPES[run.recipe]),
                  "train_worlds": {"family": args.train_worlds, "own": [run.own_world]}.get(run.source),
                  "test_worlds": tested_on, "trained": trained,
                  **score_run(run_dir, {seed: test_roots[seed] for seed in tested_on}, baseline[run.source],
                              constant, settings.precision)}
        _write_json(run_dir / "result.json", result)
        mean = result["mean"]
        print(f"{run.key}: {trained['steps']} steps in {trained['train_s']:.0f} s; Abs Rel {mean['abs_rel']:.3f} "
              f"({mean['abs_rel_ratio']:.2f}x a constant depth map's), "
              f"ATE {mean['ate_ratio']:.2f}x constant motion", flush=True)
        return result

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = [result for result in pool.map(do, runs) if result is not None]
    rows = aggregate(results)
    summary = {"runs": {result["key"]: result for result in results}, "baselines": baseline, "constant_depth": constant,
               "test_sequences": sequences, "means": rows, "trained": trained_now, "wall_s": time.monotonic() - started}
    _write_json(args.out / "transfer.json", summary)
    text = markdown(args, settings, rules, rows, baseline, constant, sequences, threads)
    (args.out / "transfer.md").write_text(text)
    print(text, flush=True)
    return summary


if __name__ == "__main__":
    main()
