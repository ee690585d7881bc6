"""`vid2depth demo`: the whole system on the synthetic world, measured against its ground truth.

It renders a street dataset (training, validation and held-out test scenes), trains both
networks with every loss for a fixed number of steps (a wall-clock budget caps each model, and
the report says when it cut one short), evaluates depth on the test scenes against
their exact depth and ego-motion by snippet ATE on a test sequence, and writes a report folder
(metrics in JSON and Markdown, pictures, one HTML page). The trivial baseline of the paper's
Table 1 ("train set mean": one constant depth everywhere) and a constant-motion baseline (the
mean training motion, like the paper's "Mean Odom.") are measured on the same frames, so that a
reader sees how much was learned.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vid2depth.config import Config, DataConfig, LossConfig, ModelConfig, TrainConfig, vehicle_recipe
from vid2depth.data.synthetic import SynthSettings, generate_dataset, load_sequence
from vid2depth.demo import report
from vid2depth.demo.settings import (  # noqa: F401 (also imported from here)
    ABLATIONS,
    DEMO_OTHER_S,
    DEMO_STEP_S,
    DEMO_STEPS,
    MOVING_ABLATIONS,
    DemoSettings,
    add_world_arguments,
    world_settings,
)
from vid2depth.eval.depth import evaluate_depth_arrays, format_region_table
from vid2depth.eval.evaluate import evaluate_pose_snippets, moving_regions, synthetic_sequence_dirs
from vid2depth.eval.infer import model_device, predict_depth, predict_trajectory
from vid2depth.eval.pose import ate_over_snippets, invert_rigid, snippet_starts
from vid2depth.eval.visualize import plot_trajectory
from vid2depth.precision import cpu_description, for_inference, resolve_precision
from vid2depth.training.checkpoint import load_models
from vid2depth.training.trainer import train

MAX_DEPTH = 80.0
"""Depth cap of the demo's evaluation (the standard KITTI cap)."""


def world_dataset(settings: DemoSettings, kind: str, motion: str) -> Path:
    """The demo's synthetic world of `kind` seen with `motion`, rendered into `settings.out/data` (or reused)."""
    # Only streets have roads for the vehicles (a cross-domain demo trains on a static park).
    moving = settings.moving_objects if kind == "street" else 0
    name = f"{kind}_{motion}_{settings.height}x{settings.width}" + (f"_moving{moving}" if moving else "")
    root = Path(settings.out) / "data" / name
    generate_dataset(
        root,
        SynthSettings(kind=kind, motion=motion, height=settings.height, width=settings.width, moving_objects=moving),
        num_scenes=settings.train_scenes,
        frames_per_scene=settings.frames_per_scene,
        seed=settings.seed,
        num_val_scenes=1,
        num_test_scenes=1,
        workers=settings.workers,
    )
    return root


@dataclass(frozen=True)
class Experiment:
    """One trained model of the demo."""

    train_root: Path
    """Its training data."""
    dataset: str
    """What it was trained on, for the tables."""
    loss_changes: dict = dataclasses.field(default_factory=dict)
    """Fields of the loss config that differ from the demo's."""
    budgets: int = 1
    """How many of the demo's budgets (seconds and steps) it trains for."""
    init_from: str | None = None
    """Name of an earlier experiment whose chosen checkpoint starts this one (fine-tuning)."""


def _experiments(settings: DemoSettings) -> tuple[dict[str, Experiment], Path, Path]:
    """The models to train, in order; the training data of the constant baselines; the data
    whose test scenes evaluate them all."""
    if settings.cross_domain:
        park = world_dataset(settings, "park", "handheld")
        experiments = {"All losses (park/hand-held -> street)": Experiment(park, "park/hand-held")}
        return experiments, park, world_dataset(settings, "street", "drive")
    street = world_dataset(settings, "street", "drive")
    if settings.finetune:
        park = world_dataset(settings, "park", "handheld")
        experiments = {
            "Park only (pre-training)": Experiment(park, "park/hand-held"),
            "Park, then street (fine-tuned)": Experiment(
                street, "park/hand-held + street", init_from="Park only (pre-training)"
            ),
            "Street only, both budgets": Experiment(street, "street", budgets=2),
            "Street only, fine-tuning budget": Experiment(street, "street"),
        }
        return experiments, street, street
    ablations = MOVING_ABLATIONS if settings.moving_objects else ABLATIONS
    names = ablations if settings.ablation else {"All losses": {}}
    return {name: Experiment(street, "street", changes) for name, changes in names.items()}, street, street


def experiment_config(settings: DemoSettings, experiment: Experiment, init_from: Path | None = None) -> Config:
    """The demo's training config of one experiment."""
    config = Config(
        data=DataConfig(roots=(str(experiment.train_root),), height=settings.height, width=settings.width, num_workers=1),
        model=ModelConfig(width=settings.width_mult, learn_intrinsics=settings.learn_intrinsics),
        # Mean-normalised smoothness: with the release's raw disparity, short runs lower the term
        # by pushing every disparity down at once and settle on a near-constant depth.
        loss=dataclasses.replace(LossConfig(normalize_smoothness=True), **experiment.loss_changes),
        train=TrainConfig(
            lr=settings.lr,
            time_budget_s=experiment.budgets * settings.train_budget_s,
            max_steps=None if settings.max_steps is None else experiment.budgets * settings.max_steps,
            init_from="" if init_from is None else str(init_from),
            epochs=1000,
            seed=settings.seed,
            device=settings.device,
            precision=settings.precision,
            log_every=5,
            image_log_every=200,
            checkpoint_every=200,
        ),
    )
    if settings.motion_model == "vehicle" and not (settings.cross_domain or settings.finetune):
        return config.with_overrides(list(vehicle_recipe(settings.learn_intrinsics)))
    return config


def held_out_frames(data_root: Path) -> tuple[np.ndarray, np.ndarray, list]:
    """Frames `(F, H, W, 3)`, depths `(F, H, W)` and sequences of the test scenes of `data_root`."""
    frames, depths, sequences = [], [], []
    for directory in synthetic_sequence_dirs(data_root, "test"):
        sequence = load_sequence(directory)
        frames.append(sequence.frames)
        depths.append(sequence.depths)
        sequences.append(sequence)
    return np.concatenate(frames), np.concatenate(depths), sequences


def train_set_mean_depth(data_root: Path, max_depth: float = MAX_DEPTH) -> float:
    """Mean ground-truth depth over the valid pixels of every training frame."""
    total, count = 0.0, 0
    for directory in synthetic_sequence_dirs(data_root, "train"):
        depths = load_sequence(directory).depths
        valid = (depths > 1e-3) & (depths < max_depth)
        total += float(depths[valid].sum())
        count += int(valid.sum())
    return total / max(count, 1)


def mean_motion_snippets(data_root: Path, num_frames: int, seq_length: int) -> np.ndarray:
    """Snippets that repeat the mean training motion: `(S, L, 4, 4)` relative to the first frame.

    The mean of the training set's frame-to-frame motions (translation averaged, rotation taken
    as identity since turns average out) chained over each snippet.
    """
    steps = []
    for directory in synthetic_sequence_dirs(data_root, "train"):
        poses = load_sequence(directory).poses
        steps.extend((invert_rigid(poses[k]) @ poses[k + 1])[:3, 3] for k in range(len(poses) - 1))
    mean_step = np.eye(4)
    mean_step[:3, 3] = np.mean(steps, axis=0)
    snippet = [np.eye(4)]
    for _ in range(seq_length - 1):
        snippet.append(snippet[-1] @ mean_step)
    return np.repeat(np.stack(snippet)[None], len(snippet_starts(num_frames, seq_length)), axis=0)


def chosen_checkpoint(run_dir: Path) -> Path:
    """The checkpoint the demo evaluates (and fine-tunes from): best.pt, else last.pt."""
    best = run_dir / "checkpoints" / "best.pt"
    return best if best.is_file() else run_dir / "checkpoints" / "last.pt"


def evaluate_test_scene(run_dir: Path, data_root_test: Path, device: str, precision: str, checkpoint: Path | None = None) -> dict:
    """Depth and ego-motion on the test scene of `data_root_test`, of `checkpoint` (default: the
    run's `chosen_checkpoint`)."""
    checkpoint = checkpoint or chosen_checkpoint(run_dir)
    where = None if device == "auto" else device
    depth_net, pose_net, config = load_models(checkpoint, where)
    depth_net, pose_net, _ = for_inference(depth_net, pose_net, precision, model_device(depth_net, where))
    height, width = config.data.height, config.data.width
    frames, gts, sequences = held_out_frames(data_root_test)
    preds = predict_depth(depth_net, frames, height, width, where, progress=False)
    depth = evaluate_depth_arrays(list(gts), list(preds), (MAX_DEPTH,), crop=None, regions=moving_regions(sequences))
    sequence = sequences[0]
    pose = evaluate_pose_snippets(
        pose_net, sequence.frames, sequence.poses, config.model.num_frames, height, width, where, progress=False
    )
    trajectory = predict_trajectory(pose_net, sequence.frames, config.model.num_frames, height, width, where)
    return {"checkpoint": str(checkpoint), "depth": depth, "pose": pose, "preds": preds, "trajectory": trajectory}


def scale_aligned(trajectory: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """The trajectory `(N, 4, 4)` with its positions scaled by the least-squares factor that best
    matches the ground truth's (a monocular trajectory is known only up to scale)."""
    pred, gt = trajectory[:, :3, 3], ground_truth[:, :3, 3] - ground_truth[:1, :3, 3]
    scale = float((pred * gt).sum() / max((pred**2).sum(), 1e-12))
    out = trajectory.copy()
    out[:, :3, 3] *= scale
    return out


def run_demo(settings: DemoSettings) -> Path:
    """Run the demo and return the path of the report's HTML page."""
    settings = settings.resolved()
    training_precision(settings)  # a bad precision or VID2DEPTH_CPU_BF16 stops here, before any rendering
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    report_dir = out / "report"
    report_dir.mkdir(exist_ok=True)
    started = time.monotonic()

    experiments, train_root, test_root = _experiments(settings)
    print(f"data ready in {time.monotonic() - started:.0f} s: {train_root}", flush=True)

    results = {}
    for name, experiment in experiments.items():
        run_dir = out / "runs" / run_slug(name)
        init_from = None if experiment.init_from is None else chosen_checkpoint(out / "runs" / run_slug(experiment.init_from))
        config = experiment_config(settings, experiment, init_from)
        start = f" from {init_from}" if init_from else ""
        steps = config.train.max_steps
        length = f"{steps} steps (time cap {config.train.time_budget_s:.0f} s)" if steps else \
            f"{config.train.time_budget_s:.0f} s"
        print(f"training '{name}' for {length}{start} -> {run_dir}", flush=True)
        train_started = time.monotonic()
        outcome = train(config, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file())
        cut_short = cut_short_warning(name, outcome.stop_reason, outcome.step, steps, config.train.time_budget_s)
        if cut_short:
            print(cut_short, flush=True)
        results[name] = evaluate_test_scene(run_dir, test_root, settings.device, settings.precision)
        results[name].update(run_dir=run_dir, dataset=experiment.dataset, steps=outcome.step,
                             train_s=time.monotonic() - train_started, cut_short=cut_short,
                             precision=training_precision(settings))

    frames, gts, sequences = held_out_frames(test_root)
    constant = train_set_mean_depth(train_root)
    baseline_depth = evaluate_depth_arrays(list(gts), [np.full_like(g, constant) for g in gts], (MAX_DEPTH,), crop=None,
                                           regions=moving_regions(sequences))
    seq_length = 3
    baseline_pose = ate_over_snippets(
        sequences[0].poses, mean_motion_snippets(train_root, len(sequences[0].poses), seq_length)
    )
    return _write_report(settings, report_dir, results, baseline_depth, baseline_pose, frames, gts, sequences,
                         time.monotonic() - started)


def cut_short_warning(name: str, stop_reason: str, step: int, steps: int | None, budget_s: float) -> str | None:
    """The line that says the time cap stopped model `name` before its `steps`, else None."""
    if steps is None or stop_reason != "time_budget" or step >= steps:
        return None
    return (f"warning: '{name}' stopped at step {step} of {steps}: the time cap of {budget_s:.0f} s came first "
            f"(a machine slower than the demo's 2 CPU cores, or a busy one); its figures are not those of "
            f"{steps} steps (--budget raises the cap)")


def _training_device(settings: DemoSettings) -> str:
    return ("cuda" if torch.cuda.is_available() else "cpu") if settings.device == "auto" else settings.device


def training_precision(settings: DemoSettings) -> str:
    """The precision the demo's models train in on this machine ("fp32" or "bf16")."""
    return resolve_precision(settings.precision, _training_device(settings), (settings.height, settings.width))


def machine_line(settings: DemoSettings) -> str:
    """The machine and precision of a run, for the report: the CPU's instruction set or the GPU."""
    device = _training_device(settings)
    where = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else cpu_description()
    threads = torch.get_num_threads()
    return f"{where}, {threads} thread{'s' if threads > 1 else ''}, training precision {training_precision(settings)}"


def run_slug(name: str) -> str:
    """The run folder's name of an experiment's name."""
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


def _write_report(settings, report_dir, results, baseline_depth, baseline_pose, frames, gts, sequences, elapsed) -> Path:
    cap = f"{MAX_DEPTH:g}"
    train_label = "park/hand-held" if settings.cross_domain else "street"
    rows = [{"Method": "Train set mean (constant depth)", "Dataset": train_label, "Cap": f"{cap} m",
             "Steps": "–", "Train s": "–", **baseline_depth["caps"][cap]}]
    for name, result in results.items():
        rows.append({"Method": name, "Dataset": result["dataset"], "Cap": f"{cap} m", "Steps": result["steps"],
                     "Train s": f"{result['train_s']:.0f}", **result["depth"]["caps"][cap]})
    depth_table = report.metrics_markdown(rows, ("Method", "Dataset", "Cap", "Steps", "Train s"))
    region_table = format_region_table({"Train set mean (constant depth)": baseline_depth,
                                        **{name: result["depth"] for name, result in results.items()}})
    tables = [("Depth on held-out test scenes", depth_table)]
    if region_table:
        tables.append(("Depth on moving objects and on the static scene", region_table))

    pose_lines = [
        "| Method | Snippets | ATE (SfMLearner; paper Table 2) | ATE (true RMSE) |",
        "|---|---|---|---|",
    ]
    for name, pose in [("Mean training motion", baseline_pose)] + [(n, r["pose"]) for n, r in results.items()]:
        s, r = pose["ate_sfmlearner"], pose["ate_rmse"]
        pose_lines.append(f"| {name} | {pose['num_snippets']} | {s['mean']:.4f} ± {s['std']:.4f} | "
                          f"{r['mean']:.4f} ± {r['std']:.4f} |")
    pose_table = "\n".join(pose_lines) + "\n"

    first = next(iter(results.values()))
    picks = np.linspace(0, len(frames) - 1, 4).round().astype(int)
    report.depth_grid(frames[picks], first["preds"][picks], gts[picks], report_dir / "depth_grid.png", MAX_DEPTH)
    report.plot_training_curves(first["run_dir"], report_dir / "training_curves.png")
    gt_poses = sequences[0].poses
    plot_trajectory(
        report_dir / "trajectory.png",
        [gt_poses, scale_aligned(first["trajectory"], gt_poses)],
        ["ground truth", "predicted (scale-aligned)"],
        title="Test sequence, top view",
    )

    metrics = {
        "settings": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(settings).items()},
        "machine": machine_line(settings),
        "precision": training_precision(settings),
        "elapsed_s": elapsed,
        "baseline": {"depth": baseline_depth, "pose": baseline_pose},
        "experiments": {n: {"depth": r["depth"], "pose": r["pose"], "checkpoint": r["checkpoint"],
                            "steps": r["steps"], "train_s": r["train_s"], "cut_short": r["cut_short"]}
                        for n, r in results.items()},
    }
    (report_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default))
    tables.append(("Ego-motion on a held-out test sequence", pose_table))
    warnings = [r["cut_short"] for r in results.values() if r["cut_short"]]
    intro = _intro(settings, elapsed) + "".join(f"\n\n**{line}**" for line in warnings)
    markdown = f"# vid2depth demo\n\n{intro}\n\n" + "".join(
        f"## {heading}\n\n{table}\n" for heading, table in tables)
    (report_dir / "metrics.md").write_text(markdown)
    page = report.write_html(
        report_dir,
        "vid2depth demo",
        intro,
        tables,
        [("Input, predicted depth, ground truth, error", "depth_grid.png"),
         ("Training curves", "training_curves.png"),
         ("Trajectory of a test sequence", "trajectory.png")],
    )
    print(markdown)
    print(f"report: {page.resolve()}")
    return page


def _intro(settings: DemoSettings, elapsed: float) -> str:
    moving = f" with {settings.moving_objects} moving vehicles each" if settings.moving_objects else ""
    length = (f"{settings.train_budget_s:.0f} s" if settings.max_steps is None else
              f"{settings.max_steps} steps (time cap {settings.train_budget_s:.0f} s)")
    return (f"Synthetic world, {settings.train_scenes} training scenes{moving} of {settings.frames_per_scene} frames at "
            f"{settings.height}x{settings.width}, width multiplier {settings.width_mult}, "
            f"{length} of training per model"
            f"{' (twice that for street only, both budgets)' if settings.finetune else ''}, seed {settings.seed}; "
            f"{machine_line(settings)}; "
            f"depth is median-scaled per image and capped at {MAX_DEPTH:g} m; total {elapsed:.0f} s.")


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
