"""Learning from a hand-held ride: the diagnosis and the cross-domain figures of docs/findings.md.

    python scripts/handheld.py --out handheld_out --steps 300 --runs bike-every1,bike-every3
        [--hand-held] [--set loss.automask=true] [--tag automask] [--every 50] [--figure docs/images/handheld.png]
        [--height 64 --width 208 --width-mult 0.25 --scenes 10 --frames 60]
    python scripts/handheld.py --parallax [--parallax-frames 100]
    python scripts/handheld.py --out handheld_out --steps 2000 --cameras street-drive-s0,bike-every6-hand-held-s0

`--parallax` only prints the parallax and the turn that `prepare video --every auto` measures at
each stride on the first 100 frames of a street scene at 128x416 seen from the bike, the 5-fps
hand-held ride and the car, the stride it chooses for each and whether it calls it hand-held (`--parallax-frames` renders fewer frames).

`--cameras` only scores the `best.pt` of finished runs (OUT/runs/<RUN>_<steps>, RUN as in
OUT/handheld_<steps>.json) on the street/drive world's held-out test scene seen by other
cameras (`CAMERAS`: the car's own, and the car's motion seen with the bike's field of view,
height or pitch, or all three), to tell how much of the bike -> street gap is the camera's.

Renders the street world seen from a bike (`synth --kind street --motion bike`, at frame strides
1, 3, 6, 9 and 12) and from a car (the demo's `street`/`drive` data), trains the demo's CPU recipe (64x208,
width multiplier 0.25, lr 1e-3, mean-normalised smoothness: `vid2depth.demo.pipeline.experiment_config`) on
each chosen run for exactly `--steps` steps, keeping a checkpoint every `--every` steps, and
evaluates every checkpoint:

- on the run's own held-out test scene: the pose network's rotation error (degrees per frame:
  the angle of R_pred^T R_true), the angle between predicted and true translation, the predicted
  rotation's size, depth Abs Rel (median-scaled, 80 m cap), and the spread (std / mean per image)
  of predicted and true depth on the same pixels;
- on the street/drive world's held-out test scene (the cross-domain target): Abs Rel and spread.

Finished runs are reused (a run folder that already has the steps is only evaluated). Writes
OUT/handheld_<steps>.json, prints a Markdown table of the last checkpoints, and with `--figure`
draws the curves of every run in OUT/handheld_<steps>.json. The world's size options (`vid2depth
demo`'s) default to the demo's CPU world; the script's smoke test passes a tiny one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from vid2depth.config import HAND_HELD  # noqa: E402
from vid2depth.data.parallax import ANALYSED_FRAMES, MAX_EVERY, choose_every, looks_hand_held, measure_motion  # noqa: E402
from vid2depth.data.synthetic import SynthSettings, generate_dataset  # noqa: E402
from vid2depth.data.synthetic.dataset import render_sequence  # noqa: E402
from vid2depth.demo import pipeline  # noqa: E402
from vid2depth.eval.depth import evaluate_depth_arrays  # noqa: E402
from vid2depth.fileio import atomic_write  # noqa: E402
from vid2depth.eval.infer import predict_depth, predict_snippet_motions  # noqa: E402
from vid2depth.eval.metrics import depth_spread, valid_mask  # noqa: E402
from vid2depth.eval.pose import invert_rigid, rotation_angle_deg, snippet_starts, translation_angle_deg  # noqa: E402
from vid2depth.training.checkpoint import load_models  # noqa: E402
from vid2depth.training.trainer import train  # noqa: E402

RUNS: dict[str, tuple[str, int]] = {
    "bike-every1": ("bike", 1),
    "bike-every3": ("bike", 3),
    "bike-every6": ("bike", 6),
    "bike-every9": ("bike", 9),
    "bike-every12": ("bike", 12),
    "street-drive": ("drive", 1),
}
"""The runs: name -> (motion, frame stride) of their street-world training data."""


CAMERAS: dict[str, dict] = {
    "car (the test scene)": {},
    "car, the bike's 50.9° field of view": {"hfov_deg": 50.9},
    "car, the bike's height 1.3 m": {"camera_height": 1.3},
    "car, the bike's pitch -3°": {"camera_pitch_deg": -3.0},
    "car, the bike's camera (all three)": {"hfov_deg": 50.9, "camera_height": 1.3, "camera_pitch_deg": -3.0},
}
"""`--cameras`: the street/drive test scene's motion and world, seen by these cameras (`SynthSettings` fields)."""


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("handheld_out"))
    parser.add_argument("--steps", type=int, default=300, help="training steps of each run (default 300)")
    parser.add_argument("--every", type=int, default=50, help="steps between evaluated checkpoints (default 50)")
    parser.add_argument("--runs", default="bike-every1,bike-every3", help=f"comma-separated, of {', '.join(RUNS)}")
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                        help="override a field of the demo's config in these runs (repeatable; name them with --tag)")
    parser.add_argument("--hand-held", action="store_true",
                        help="train with `vid2depth train --hand-held`'s recipe (vid2depth.config.HAND_HELD), before --set")
    parser.add_argument("--tag", default="", help="suffix of the run names, for runs with --set or --hand-held")
    parser.add_argument("--figure", type=Path, default=None, help="draw the curves of every run in the results")
    parser.add_argument("--cameras", default=None, metavar="RUN,RUN",
                        help="only score these finished runs' best.pt on the street test scene seen by other cameras")
    parser.add_argument("--parallax", action="store_true", help="only print the parallax of each motion and stride")
    parser.add_argument("--parallax-frames", type=int, default=ANALYSED_FRAMES,
                        help=f"frames rendered and measured per motion with --parallax (default: {ANALYSED_FRAMES}, "
                        "what --every auto measures)")
    pipeline.add_world_arguments(parser)
    args = parser.parse_args(argv)
    args.runs = [name for name in args.runs.split(",") if name]
    unknown = [name for name in args.runs if name not in RUNS]
    if unknown:
        parser.error(f"--runs: unknown {', '.join(unknown)}; choose from {', '.join(RUNS)}")
    if (args.set or args.hand_held) and not args.tag:
        parser.error("--set and --hand-held need a --tag naming the changed runs")
    args.set = [*(HAND_HELD if args.hand_held else ()), *args.set]
    return args


def _data(settings: pipeline.DemoSettings, motion: str, every: int) -> Path:
    """The street world seen with `motion` at frame stride `every`; drive at stride 1 is the demo's data."""
    if (motion, every) == ("drive", 1):
        return pipeline.world_dataset(settings, "street", "drive")
    root = settings.out / "data" / f"street_{motion}_every{every}_{settings.height}x{settings.width}"
    generate_dataset(root, SynthSettings(kind="street", motion=motion, height=settings.height, width=settings.width,
                                         every=every),
                     num_scenes=settings.train_scenes, frames_per_scene=settings.frames_per_scene, seed=settings.seed,
                     num_val_scenes=1, num_test_scenes=1, workers=settings.workers, progress=False)
    return root


def _depth_scores(depth_net, frames: np.ndarray, gts: np.ndarray, height: int, width: int) -> dict:
    preds = predict_depth(depth_net, frames, height, width, progress=False)
    depth = evaluate_depth_arrays(list(gts), list(preds), (pipeline.MAX_DEPTH,), crop=None)["caps"][f"{pipeline.MAX_DEPTH:g}"]
    masks = [valid_mask(gt, max_depth=pipeline.MAX_DEPTH, crop=None) for gt in gts]
    return {"abs_rel": depth["abs_rel"], "a1": depth["a1"],
            "spread": float(np.mean([depth_spread(p, m) for p, m in zip(preds, masks)])),
            "gt_spread": float(np.mean([depth_spread(g, m) for g, m in zip(gts, masks)]))}


def evaluate_checkpoint(path: Path, own_root: Path, street_root: Path) -> dict:
    depth_net, pose_net, config = load_models(path, "cpu")
    height, width = config.data.height, config.data.width
    frames, gts, sequences = pipeline.held_out_frames(own_root)
    sequence = sequences[0]
    starts = list(snippet_starts(len(sequence.frames), config.model.num_frames))
    motions = predict_snippet_motions(pose_net, sequence.frames, starts, config.model.num_frames, height, width)
    poses = sequence.poses
    truth = np.stack([[invert_rigid(poses[s + k]) @ poses[s + k + 1] for k in range(config.model.num_frames - 1)]
                      for s in starts])  # (S, L-1, 4, 4), T_k_{k+1} like the predictions
    own = _depth_scores(depth_net, frames, gts, height, width)
    street_frames, street_gts, _ = pipeline.held_out_frames(street_root)
    return {
        "rotation_error_deg": float(rotation_angle_deg(np.swapaxes(motions[..., :3, :3], -1, -2) @ truth[..., :3, :3]).mean()),
        "rotation_pred_deg": float(rotation_angle_deg(motions[..., :3, :3]).mean()),
        "rotation_true_deg": float(rotation_angle_deg(truth[..., :3, :3]).mean()),
        "translation_angle_deg": float(translation_angle_deg(motions[..., :3, 3], truth[..., :3, 3]).mean()),
        "own": own,
        "street": _depth_scores(depth_net, street_frames, street_gts, height, width),
    }


def run(settings: pipeline.DemoSettings, name: str, steps: int, every: int, overrides: list[str], tag: str) -> dict:
    motion, stride = RUNS[name]
    root = _data(settings, motion, stride)
    street_root = pipeline.world_dataset(settings, "street", "drive")
    config = pipeline.experiment_config(settings, pipeline.Experiment(root, name)).with_overrides(
        ["train.time_budget_s=null", f"train.max_steps={steps}", f"train.checkpoint_every={every}",
         "train.keep_step_checkpoints=true", "train.image_log_every=0", *overrides])
    run_dir = settings.out / "runs" / f"{name}{'-' + tag if tag else ''}_{steps}"
    started = time.monotonic()
    outcome = train(config, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file())
    train_s = time.monotonic() - started
    print(f"{run_dir.name}: {outcome.step} steps in {train_s:.0f} s (load average {os.getloadavg()[0]:.1f})", flush=True)
    validations = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    checkpoints = sorted((run_dir / "checkpoints").glob("step_*.pt"))
    rows = [{"step": int(path.stem.split("_")[1]), **evaluate_checkpoint(path, root, street_root)} for path in checkpoints]
    chosen = pipeline.chosen_checkpoint(run_dir)
    return {"motion": motion, "every": stride, "overrides": overrides, "steps": outcome.step, "train_s": train_s,
            "collapse_warning": outcome.collapse_warning,
            "val_depth_spread": [(v["step"], v["val"]["depth_spread"]) for v in validations],
            "checkpoints": rows, "chosen": {"checkpoint": chosen.name, **evaluate_checkpoint(chosen, root, street_root)}}


def table(results: dict) -> str:
    lines = ["| Run | Steps | Rotation error °/frame (true size) | Translation angle ° | Abs Rel own | "
             "spread own (truth) | Abs Rel street | spread street (truth) | warned |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, result in results.items():
        c = result["chosen"]
        lines.append(
            f"| {name} | {result['steps']} | {c['rotation_error_deg']:.2f} ({c['rotation_true_deg']:.2f}) | "
            f"{c['translation_angle_deg']:.1f} | {c['own']['abs_rel']:.3f} | {c['own']['spread']:.2f} "
            f"({c['own']['gt_spread']:.2f}) | {c['street']['abs_rel']:.3f} | {c['street']['spread']:.2f} "
            f"({c['street']['gt_spread']:.2f}) | {'yes' if result['collapse_warning'] else 'no'} |")
    return "\n".join(lines) + "\n"


def plot(results: dict, path: Path) -> None:
    panels = [("rotation_ratio", "rotation error / true rotation\n(1: no better than none)"),
              ("translation_angle_deg", "translation angle error (°)"),
              (("own", "spread"), "predicted depth std/mean, own test"), (("own", "abs_rel"), "Abs Rel, own test"),
              (("street", "abs_rel"), "Abs Rel, street/drive test")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6))
    for (key, title), axis in zip(panels, axes):
        for name, result in results.items():
            rows = result["checkpoints"]
            if key == "rotation_ratio":
                value = lambda r: r["rotation_error_deg"] / r["rotation_true_deg"]  # noqa: E731
            else:
                value = (lambda r: r[key]) if isinstance(key, str) else (lambda r: r[key[0]][key[1]])
            line, = axis.plot([r["step"] for r in rows], [value(r) for r in rows], "o-", markersize=3, label=name)
            if key == ("own", "spread"):
                axis.axhline(rows[-1]["own"]["gt_spread"], color=line.get_color(), linestyle=":", linewidth=1)
        axis.set(xlabel="step", title=title)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def camera_table(settings: pipeline.DemoSettings, steps: int, names: list[str]) -> dict:
    """Abs Rel and spread of each run's `best.pt` on the street test scene seen by each of `CAMERAS`."""
    runs = {name: settings.out / "runs" / f"{name}_{steps}" for name in names}
    missing = [str(path) for path in runs.values() if not (path / "checkpoints" / "best.pt").is_file()]
    if missing:
        raise SystemExit(f"--cameras: no finished run (checkpoints/best.pt) in {', '.join(missing)}")
    networks = {name: load_models(run_dir / "checkpoints" / "best.pt", "cpu") for name, run_dir in runs.items()}
    street_root = pipeline.world_dataset(settings, "street", "drive")
    scores: dict[str, dict[str, dict]] = {name: {} for name in names}
    for camera, fields in CAMERAS.items():
        # The street data's test scene (its seed key does not depend on the number of scenes),
        # rendered again by this camera; the car's own camera is the street data itself.
        root = street_root
        if fields:
            tag = "_".join(f"{key}{value:g}" for key, value in fields.items())
            root = settings.out / "data" / f"street_drive_{settings.height}x{settings.width}_{tag}"
            generate_dataset(root, SynthSettings(kind="street", motion="drive", height=settings.height,
                                                 width=settings.width, **fields),
                             num_scenes=1, frames_per_scene=settings.frames_per_scene, seed=settings.seed,
                             num_val_scenes=1, num_test_scenes=1, workers=settings.workers, progress=False)
        frames, gts, _ = pipeline.held_out_frames(root)
        for name, (depth_net, _, config) in networks.items():
            scores[name][camera] = _depth_scores(depth_net, frames, gts, config.data.height, config.data.width)
    lines = ["| street test scene seen by | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for camera in CAMERAS:
        cells = [f"{scores[n][camera]['abs_rel']:.3f} ({scores[n][camera]['spread']:.2f} of "
                 f"{scores[n][camera]['gt_spread']:.2f})" for n in names]
        lines.append(f"| {camera} | " + " | ".join(cells) + " |")
    print("Abs Rel of best.pt (predicted spread of the truth's)\n" + "\n".join(lines))
    text = json.dumps(scores, indent=1)
    atomic_write(settings.out / f"handheld_cameras_{steps}.json", lambda handle: handle.write(text.encode()))
    return scores


def parallax_table(num_frames: int = ANALYSED_FRAMES) -> str:
    lines = ["Parallax / turn, pixels at 416 across, per stride",
             "| Motion | " + " | ".join(f"every {k}" for k in range(1, MAX_EVERY + 1)) + " | --every auto | "
             "hand-held there (turn ≥ half the parallax) |",
             "|---|" + "---|" * (MAX_EVERY + 2)]
    for motion in ("bike", "handheld", "drive"):
        settings = SynthSettings(kind="street", motion=motion, height=128, width=416)
        frames = render_sequence(settings, num_frames, seed=0).frames
        parallax, turn, width = measure_motion(frames, settings.intrinsics())
        cells = [f"{parallax[k]:.1f} / {turn[k]:.1f}" if k in parallax else "–" for k in range(1, MAX_EVERY + 1)]
        every = choose_every(parallax, width)
        held = "yes" if looks_hand_held(parallax, turn, every) else "no"
        lines.append(f"| {motion} | " + " | ".join(cells) + f" | {every} | {held} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(sys.argv[1:] if argv is None else argv)
    if args.parallax:
        print(parallax_table(args.parallax_frames))
        return {}
    settings = pipeline.DemoSettings(out=args.out, device="cpu", workers=1, motion_model="free",
                                     **pipeline.world_settings(args)).resolved()
    if args.cameras is not None:
        return camera_table(settings, args.steps, [name for name in args.cameras.split(",") if name])
    results_path = args.out / f"handheld_{args.steps}.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for name in args.runs:
        key = f"{name}-{args.tag}" if args.tag else name
        result = run(settings, name, args.steps, args.every, args.set, args.tag)
        # Read again before writing: another process of this script may share OUT (one run each),
        # and a run takes minutes.
        results = json.loads(results_path.read_text()) if results_path.is_file() else {}
        results[key] = result
        text = json.dumps(results, indent=1)
        atomic_write(results_path, lambda handle: handle.write(text.encode()))
    print(table(results))
    if args.figure is not None:
        plot(results, args.figure)
    return results


if __name__ == "__main__":
    main()
