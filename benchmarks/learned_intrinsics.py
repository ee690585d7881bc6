"""Learned intrinsics (`model.learn_intrinsics`) on the synthetic world, whose intrinsics are exact.

Not part of `make bench` (it trains five models). At the demo's size and settings (`vid2depth
demo`'s config: 64x208, depth width 0.25, lr 1e-3, normalised smoothness, 10 training scenes of
60 frames, seed 0), for the same number of steps each:

- park/hand-held (a shaking camera: it rotates) with the true K;
- the same with `--learn-intrinsics`, which starts from `UNKNOWN_CAMERA_HFOV_DEG` (60 degrees;
  the truth is 50.9, so the start is 17.5 % short in focal length);
- the same learned as Gordon et al. published (`GORDON`: the camera from the ego-motion
  bottleneck, fx and fy apart, metric motions), the way this option began;
- the same with a K 20 % wrong (fx, fy x 0.8 in every `_cam.txt`), not learned: what a wrong
  guess costs;
- street/drive (little rotation: mostly forward motion) with `--learn-intrinsics`, to show how
  poorly translation determines the focal length.

Each model is evaluated as the demo does: depth Abs Rel on the held-out test scene (median-scaled,
80 m cap) and ego-motion ATE (SfMLearner, 3-frame snippets). The learned fx, fy (the checkpoint's,
the average over the validation split) are compared with the truth. The model is the demo's
choice, `best.pt`; where that is not `last.pt`, `last.pt` gets a row of its own too (a `best.pt`
chosen early carries an early camera). Writes OUT/learned_intrinsics.json and
OUT/learned_intrinsics.md.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/learned_intrinsics.py --steps 600 [--out runs/learned_intrinsics]
        [--runs learned,gordon,true,wrong,street] [--set loss.refine_motion=3 ...]
        [--height 64 --width 208 --width-mult 0.25 --scenes 10 --frames 60]

The world's size options (`vid2depth demo`'s) default to the demo's CPU world; the smoke test
passes a tiny one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vid2depth.data.format import format_intrinsics, read_intrinsics, read_split
from vid2depth.demo import pipeline
from vid2depth.demo.pipeline import DemoSettings, Experiment
from vid2depth.eval.depth import evaluate_depth_arrays
from vid2depth.eval.pose import ate_over_snippets
from vid2depth.fileio import atomic_write
from vid2depth.training.checkpoint import load_checkpoint
from vid2depth.training.trainer import train

WRONG_FACTOR = 0.8
"""The wrong guess: both focal lengths 20 % short (the learned run's 60 degree start is 17.5 % short)."""

RUNS: dict[str, tuple[str, str, str]] = {
    # name: (scene kind, motion, intrinsics: "true", "learned" or "wrong")
    "true": ("park", "handheld", "true"),
    "learned": ("park", "handheld", "learned"),
    "gordon": ("park", "handheld", "learned"),
    "wrong": ("park", "handheld", "wrong"),
    "street": ("street", "drive", "learned"),
    "street_true": ("street", "drive", "true"),
    "street_gordon": ("street", "drive", "learned"),
}
GORDON = (
    "model.learn_intrinsics=true",
    "model.intrinsics_head=features",
    "model.focal_relative_motion=false",
    "model.square_pixels=false",
)
"""Overrides that learn the intrinsics as Gordon et al. ("Depth from Videos in the Wild", ICCV
2019) published: the camera from the ego-motion bottleneck, fx and fy apart, metric motions."""
RUN_OVERRIDES = {"gordon": GORDON, "street_gordon": GORDON}
"""Settings of a run before `--set`'s."""
LABELS = {
    "true": "park/hand-held, true K",
    "learned": "park/hand-held, --learn-intrinsics (from 60 degrees)",
    "gordon": "park/hand-held, --learn-intrinsics as Gordon et al. (from 60 degrees)",
    "wrong": "park/hand-held, K 20 % short, not learned",
    "street": "street/drive, --learn-intrinsics (from 60 degrees)",
    "street_true": "street/drive, true K",
    "street_gordon": "street/drive, --learn-intrinsics as Gordon et al. (from 60 degrees)",
}


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/learned_intrinsics"),
                        help="folder for the data, the runs and the results (default runs/learned_intrinsics)")
    parser.add_argument("--steps", type=int, default=600, help="training steps per model (default 600)")
    parser.add_argument("--runs", default="learned,gordon,true,wrong,street",
                        help=f"comma-separated runs out of {','.join(RUNS)} (default learned,gordon,true,wrong,street); "
                        "empty: only the baselines of the worlds already run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the worlds, weights and data order (default 0)")
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                        help="override a field of the demo's config in every run (repeatable; the labels say it, "
                        "the runs' names do not: give such a variant its own --out)")
    pipeline.add_world_arguments(parser)
    return parser.parse_args(argv)


def wrong_copy(root: Path, out: Path, factor: float) -> Path:
    """A copy of the dataset `root` whose every `_cam.txt` has fx and fy times `factor`."""
    if not (out / "train.txt").is_file():
        tmp = out.with_name(out.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(root, tmp)
        for split in ("train", "val"):
            for ref in read_split(tmp, split):
                path = ref.cam_path(tmp)
                K = read_intrinsics(path)
                K[0, 0] *= factor
                K[1, 1] *= factor
                text = format_intrinsics(K)
                atomic_write(path, lambda handle: handle.write(text.encode()))
        tmp.rename(out)
    return out


def true_intrinsics(root: Path) -> np.ndarray:
    """The synthetic world's K of the training frames (every example has the same)."""
    ref = read_split(root, "train")[0]
    return read_intrinsics(ref.cam_path(root))


def run_key(name: str, steps: int) -> str:
    """The results' key of a run (its folder's name too)."""
    return f"{name}_{steps}"


def run_one(name: str, settings: DemoSettings, steps: int, overrides: Sequence[str] = ()) -> dict:
    kind, motion, intrinsics = RUNS[name]
    root = pipeline.world_dataset(settings, kind, motion)
    train_root = wrong_copy(root, root.with_name(root.name + "_wrongK"), WRONG_FACTOR) if intrinsics == "wrong" else root
    config = pipeline.experiment_config(settings, Experiment(train_root, f"{kind}/{motion}"))
    config = dataclasses.replace(
        config,
        model=dataclasses.replace(config.model, learn_intrinsics=intrinsics == "learned"),
        train=dataclasses.replace(config.train, time_budget_s=None, max_steps=steps, checkpoint_every=steps,
                                  image_log_every=10**6),
    ).with_overrides([*RUN_OVERRIDES.get(name, ()), *overrides])
    run_dir = settings.out / "runs" / run_key(name, steps)
    started = time.monotonic()
    train(config, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file())
    seconds = time.monotonic() - started
    result = pipeline.evaluate_test_scene(run_dir, root, "cpu", settings.precision)
    truth = true_intrinsics(root)
    row = {
        "label": LABELS[name] + "".join(f", {o}" for o in overrides),
        "steps": steps, "train_s": seconds, "run_dir": str(run_dir),
        "abs_rel": result["depth"]["caps"]["80"]["abs_rel"], "a1": result["depth"]["caps"]["80"]["a1"],
        "ate": result["pose"]["ate_sfmlearner"]["mean"],
        "true_fx": float(truth[0, 0]), "true_fy": float(truth[1, 1]),
    }
    last = run_dir / "checkpoints" / "last.pt"
    if pipeline.chosen_checkpoint(run_dir) != last:
        # best.pt may be an early checkpoint, with an early camera: last.pt too.
        at_last = pipeline.evaluate_test_scene(run_dir, root, "cpu", settings.precision, last)
        row["last"] = {"abs_rel": at_last["depth"]["caps"]["80"]["abs_rel"], "a1": at_last["depth"]["caps"]["80"]["a1"],
                       "ate": at_last["pose"]["ate_sfmlearner"]["mean"]}
        if intrinsics == "learned":
            camera = load_checkpoint(last)["learned_intrinsics"]
            row["last"].update(fx=camera[0][0], fy=camera[1][1])
    if intrinsics == "learned":
        learned = load_checkpoint(pipeline.chosen_checkpoint(run_dir))["learned_intrinsics"]
        row.update(fx=learned[0][0], fy=learned[1][1], cx=learned[0][2], cy=learned[1][2])
        # The learned focal at every validation, to see whether it had settled.
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        row["fx_by_step"] = {json.loads(line)["step"]: json.loads(line)["intrinsics"]["fx"] for line in lines}
    elif intrinsics == "wrong":
        row.update(fx=row["true_fx"] * WRONG_FACTOR, fy=row["true_fy"] * WRONG_FACTOR)
    else:
        row.update(fx=row["true_fx"], fy=row["true_fy"])
    return row


def baseline(settings: DemoSettings, kind: str, motion: str) -> dict:
    """The demo's trivial baselines on a world's test scene: one constant depth (the training
    frames' mean, median-scaled per image like every prediction) and the mean training motion."""
    root = pipeline.world_dataset(settings, kind, motion)
    _, gts, sequences = pipeline.held_out_frames(root)
    constant = pipeline.train_set_mean_depth(root)
    depth = evaluate_depth_arrays(list(gts), [np.full_like(g, constant) for g in gts], (pipeline.MAX_DEPTH,),
                                  crop=None)["caps"]["80"]
    poses = sequences[0].poses
    ate = ate_over_snippets(poses, pipeline.mean_motion_snippets(root, len(poses), 3))
    world = f"{kind}/{'hand-held' if motion == 'handheld' else motion}"
    return {"label": f"{world}, constant depth and mean motion", "abs_rel": depth["abs_rel"],
            "a1": depth["a1"], "ate": ate["ate_sfmlearner"]["mean"]}


def table(rows: dict[str, dict]) -> str:
    """The markdown table; "focal error" is the larger of the fx and fy errors."""
    lines = ["| Run | Steps | fx (truth) | fy (truth) | focal error | Abs Rel | δ<1.25 | ATE (SfMLearner) |",
             "|---|---|---|---|---|---|---|---|"]
    for row in rows.values():
        if "fx" not in row:  # a baseline
            lines.append(f"| {row['label']} | – | – | – | – | {row['abs_rel']:.3f} | {row['a1']:.3f} | {row['ate']:.4f} |")
            continue
        versions = [(row["label"], row)]
        if "last" in row:  # best.pt (the row) was not last.pt
            versions.append((row["label"] + ", last.pt", {**row, **row["last"]}))
        for label, version in versions:
            error = max(abs(version["fx"] / row["true_fx"] - 1), abs(version["fy"] / row["true_fy"] - 1))
            lines.append(
                f"| {label} | {row['steps']} | {version['fx']:.1f} ({row['true_fx']:.1f}) | "
                f"{version['fy']:.1f} ({row['true_fy']:.1f}) | {100 * error:.1f} % | {version['abs_rel']:.3f} | "
                f"{version['a1']:.3f} | {version['ate']:.4f} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(argv)
    names = [n.strip() for n in args.runs.split(",") if n.strip()]
    unknown = [n for n in names if n not in RUNS]
    if unknown:
        raise SystemExit(f"--runs: unknown run(s) {unknown}; choose from {list(RUNS)}")
    settings = DemoSettings(out=args.out, device="cpu", workers=1, seed=args.seed, motion_model="free",
                            **pipeline.world_settings(args)).resolved()
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "learned_intrinsics.json"
    rows: dict[str, dict] = {}
    for name in names:
        row = run_one(name, settings, args.steps, args.set)
        # Read again: another process of this script may share the folder (one run each).
        rows = json.loads(results_path.read_text()) if results_path.is_file() else {}
        rows[run_key(name, args.steps)] = row
        results_path.write_text(json.dumps(rows, indent=2) + "\n")
        (args.out / "learned_intrinsics.md").write_text(table(rows) + "\n")
        print(table(rows), flush=True)
    rows = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for kind, motion in sorted({RUNS[key.rsplit("_", 1)[0]][:2] for key, row in rows.items() if "fx" in row}):
        rows[f"baseline_{kind}"] = baseline(settings, kind, motion)
    results_path.write_text(json.dumps(rows, indent=2) + "\n")
    (args.out / "learned_intrinsics.md").write_text(table(rows) + "\n")
    print(table(rows), flush=True)
    return rows


if __name__ == "__main__":
    main()
