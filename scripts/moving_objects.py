"""The robust losses on the moving street world, at equal steps: the moving-objects tables of docs/findings.md.

    python scripts/moving_objects.py --steps 250 --out moving_out [--rows "Paper's loss;+ both"]
        [--static-rows all] [--seed 0] [--set loss.icp_weight=0] [--figure docs/images/moving_hole.png]
        [--height 64 --width 208 --width-mult 0.25 --scenes 6 --frames 60]

Renders the demo's street world (at the demo's CPU size, 64x208, width multiplier 0.25, lr 1e-3,
mean-normalised smoothness) with `--moving-objects` vehicles per scene and the same street
without them, trains each row of `vid2depth.demo.pipeline.MOVING_ABLATIONS` (and the paper's
loss on the static street) for exactly `--steps` steps, and scores depth on the held-out test
scene overall, on moving-object pixels and on static pixels, and ego-motion by snippet ATE.
Finished runs are reused. Prints the Markdown table and writes `OUT/results_<steps>.json` (merged
with the rows already there, so that `--rows` can split the table between processes);
`--figure` draws a test frame with a lead car: input, truth, the paper's loss, both options with
the auto-mask's margin (`FIX_ROW`; plain "+ both" where that row was not run).
The world's size options (`vid2depth demo`'s) default to the table's world; its smoke test
passes a tiny one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from vid2depth.config import LossConfig, TrainConfig  # noqa: E402
from vid2depth.demo import pipeline  # noqa: E402
from vid2depth.demo.pipeline import MOVING_ABLATIONS, DemoSettings, add_world_arguments, world_settings  # noqa: E402
from vid2depth.eval.metrics import depth_spread  # noqa: E402
from vid2depth.training.trainer import train  # noqa: E402

STATIC_SUFFIX = ", static street"
STATIC_ROW = "Paper's loss" + STATIC_SUFFIX
"""The paper's loss on the same street without moving vehicles; with `--static-rows all`, every
row of `MOVING_ABLATIONS` also runs there, so that each recipe's static-pixel error on the moving
world can be set against the same recipe on the static street (the issue's "within 10 %")."""


FIX_ROW = "+ both, margin 0.1"
"""The row the figure shows as the fix: both options, the auto-mask dropping ties."""


def _settings(args: argparse.Namespace, moving: int) -> DemoSettings:
    return DemoSettings(out=args.out, moving_objects=moving, device="cpu", workers=1, seed=args.seed, motion_model="free",
                        **world_settings(args)).resolved()


def _run(settings: DemoSettings, root: Path, name: str, changes: dict, steps: int, train_changes: dict) -> dict:
    config = pipeline.experiment_config(settings, pipeline.Experiment(root, "street", changes))
    config = dataclasses.replace(config, train=dataclasses.replace(
        config.train, time_budget_s=None, max_steps=steps, checkpoint_every=steps, image_log_every=10**6,
        **train_changes))
    run_dir = settings.out / "runs" / f"{pipeline.run_slug(name)}_{steps}"
    train(config, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file())
    result = pipeline.evaluate_test_scene(run_dir, root, "cpu", settings.precision)
    np.save(run_dir / "preds.npy", result["preds"])
    depth = result["depth"]["caps"]["80"]
    row = {"abs_rel": depth["abs_rel"], "ate": result["pose"]["ate_sfmlearner"]["mean"], "run_dir": str(run_dir),
           "depth_spread": float(np.mean([depth_spread(pred) for pred in result["preds"]]))}
    for region, values in depth.get("regions", {}).items():
        row[region] = {key: values[key] for key in ("abs_rel", "rmse", "a1", "median_ratio")}
    return row


def _table(results: dict) -> str:
    lines = ["| Loss | Abs Rel | Abs Rel, moving pixels | Abs Rel, static pixels | depth ratio, moving | Abs Rel, lead car "
             "| depth ratio, lead car | ATE (SfMLearner) | depth spread (std / mean) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, row in results.items():
        moving, static, lead = row.get("moving"), row.get("static"), row.get("lead")
        cells = [f"{row['abs_rel']:.3f}", f"{moving['abs_rel']:.3f}" if moving else "–",
                 f"{static['abs_rel']:.3f}" if static else "–", f"{moving['median_ratio']:.2f}" if moving else "–",
                 f"{lead['abs_rel']:.3f}" if lead else "–", f"{lead['median_ratio']:.2f}" if lead else "–",
                 f"{row['ate']:.4f}", f"{row['depth_spread']:.2f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _figure(results: dict, root: Path, path: Path) -> None:
    """The test frame whose moving pixels the paper's loss gets most wrong, with the fix."""
    frames, gts, sequences = pipeline.held_out_frames(root)
    moving = np.concatenate([s.moving for s in sequences])
    fix = FIX_ROW if FIX_ROW in results else "+ both"
    preds = {name: np.load(Path(results[name]["run_dir"]) / "preds.npy") for name in ("Paper's loss", fix)}

    def scaled(pred, gt):
        valid = (gt > 1e-3) & (gt < pipeline.MAX_DEPTH)
        return pred * np.median(gt[valid]) / np.median(pred[valid])

    errors = [np.median(np.abs(scaled(p, g) - g)[m & (g > 0)] / g[m & (g > 0)]) if (m & (g > 0)).sum() > 100 else 0
              for p, g, m in zip(preds["Paper's loss"], gts, moving)]
    k = int(np.argmax(errors))
    gt = gts[k]
    vmax = np.percentile(gt[gt > 0], 95)
    panels = [("input (moving vehicles outlined)", frames[k]), ("true depth", np.where(gt > 0, gt, np.nan)),
              ("paper's loss", scaled(preds["Paper's loss"][k], gt)),
              ("+ min-reprojection + auto-mask" + (", margin 0.1" if fix == FIX_ROW else ""), scaled(preds[fix][k], gt))]
    fig, axes = plt.subplots(1, 4, figsize=(16, 1.9))
    for ax, (title, image) in zip(axes, panels):
        if image.ndim == 3:
            ax.imshow(image)
            ax.contour(moving[k], levels=[0.5], colors="cyan", linewidths=0.8)
        else:
            ax.imshow(np.clip(image, 0, pipeline.MAX_DEPTH), cmap="magma_r", vmin=0, vmax=vmax)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, required=True, help="training steps per row")
    parser.add_argument("--out", type=Path, default=Path("moving_out"))
    parser.add_argument("--moving-objects", type=int, default=3, help="vehicles per scene (default: 3)")
    add_world_arguments(parser, scenes=6)
    parser.add_argument("--seed", type=int, default=0,
                        help="the worlds' and the training's seed (default: 0); give each seed its own --out")
    parser.add_argument("--rows", help=f"';'-separated rows to run (default: all, and {STATIC_ROW!r}); a row's "
                        f"name with {STATIC_SUFFIX!r} runs that recipe on the static street")
    parser.add_argument("--static-rows", choices=("paper", "all"), default="paper",
                        help="recipes also trained on the static street (default: the paper's loss only)")
    parser.add_argument("--figure", type=Path, help="also draw the hole and its fix here")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="a loss or train change for every row, e.g. loss.icp_weight=0 "
                             "(repeatable; give such a variant its own --out)")
    args = parser.parse_args(argv)
    extra, train_extra = {}, {}
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, field = key.partition(".")
        known = {"loss": LossConfig, "train": TrainConfig}.get(section)
        if known is None or field not in {f.name for f in dataclasses.fields(known)} or not value:
            raise SystemExit(f"--set {item!r}: expected loss.FIELD=VALUE or train.FIELD=VALUE")
        (extra if section == "loss" else train_extra)[field] = yaml.safe_load(value)
    wanted = None if args.rows is None else args.rows.split(";")
    results = {}
    moving = _settings(args, args.moving_objects)
    moving_root = None  # rendered on first use: a process given only static rows needs none
    for name, changes in MOVING_ABLATIONS.items():
        if wanted is None or name in wanted:
            moving_root = moving_root or pipeline.world_dataset(moving, "street", "drive")
            results[name] = _run(moving, moving_root, name, {**changes, **extra}, args.steps, train_extra)
            print(name, json.dumps(results[name]), flush=True)
    static = _settings(args, 0)
    for name, changes in MOVING_ABLATIONS.items():
        static_name = name + STATIC_SUFFIX
        if (static_name in (wanted or ()) or (wanted is None and (args.static_rows == "all" or static_name == STATIC_ROW))):
            results[static_name] = _run(static, pipeline.world_dataset(static, "street", "drive"), static_name,
                                        {**changes, **extra}, args.steps, train_extra)
            print(static_name, json.dumps(results[static_name]), flush=True)
    # Merged with the rows of earlier or parallel invocations (`--rows`), written whole or not at all.
    path = args.out / f"results_{args.steps}.json"
    merged = json.loads(path.read_text()) if path.is_file() else {}
    merged.update(results)
    order = [*MOVING_ABLATIONS, *(name + STATIC_SUFFIX for name in MOVING_ABLATIONS)]
    results = {name: merged[name] for name in sorted(merged, key=lambda n: order.index(n) if n in order else len(order))}
    partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
    partial.write_text(json.dumps(results, indent=2))
    partial.replace(path)
    print(_table(results))
    if args.figure is not None:
        _figure(results, moving_root or pipeline.world_dataset(moving, "street", "drive"), args.figure)
    return results


if __name__ == "__main__":
    main()
