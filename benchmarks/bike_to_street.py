"""The paper's Bike -> KITTI experiment in the synthetic world, at equal steps (issue #18).

Not part of `make bench`: one seed took 36 minutes on the 2-core AMD EPYC (2026-12-21, two runs
at a time: 1214 s of training for the street, 2114 s for the bike, about 55 CPU minutes in all;
the issue asked for 30). For each seed it trains,
with `scripts/handheld.py`, the demo's CPU recipe on the street world seen from a car
(`street-drive`) and, with `vid2depth train --hand-held`'s recipe, on the same world seen from a
hand-held phone on a bike (`bike-every<stride>`, `synth --motion bike` at a frame stride), both
for exactly `--steps` steps, and scores each run's `best.pt` on the car's held-out test scene
(median-scaled, 80 m cap). It prints, per seed and averaged over the seeds:

- the bike-trained Abs Rel against the street-trained at the same steps (the paper's Table 1:
  0.211 against 0.163, 1.29x; issue #18's target: at most 1.3x);
- the bike-trained depth maps' spread (std/mean per image) against half the truth's (the
  issue's "not collapsed").

Runs go two at a time by default (`--jobs`), one thread each; finished runs in OUT are reused.
Writes OUT/bike_to_street_<steps>.json.

    .venv/bin/python benchmarks/bike_to_street.py [--out runs/bike_to_street] [--steps 2000]
        [--seeds 0] [--stride 6] [--jobs 2] [--height 64 --width 208 --width-mult 0.25 --scenes 10 --frames 60]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from vid2depth.demo.pipeline import add_world_arguments

ROOT = Path(__file__).resolve().parents[1]
HANDHELD = ROOT / "scripts" / "handheld.py"
TARGET_RATIO = 1.3
"""Issue #18: the bike-trained Abs Rel at most this many times the street-trained."""


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bike_to_street"))
    parser.add_argument("--steps", type=int, default=2000, help="training steps of every run (default 2000)")
    parser.add_argument("--every", type=int, default=1000,
                        help="steps between kept and evaluated step checkpoints (default 1000; the validation that "
                        "picks best.pt runs every epoch whatever this is)")
    parser.add_argument("--seeds", default="0", help="comma-separated train.seed values (default 0)")
    parser.add_argument("--stride", type=int, default=6, choices=(1, 3, 6, 9, 12),
                        help="frame stride of the bike ride (default 6, the paper's sampling of its bike videos)")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once, one thread each (default 2)")
    add_world_arguments(parser)
    args = parser.parse_args(argv)
    try:
        args.seeds = [int(seed) for seed in args.seeds.split(",") if seed]
    except ValueError:
        parser.error(f"--seeds: expected comma-separated integers, got {args.seeds!r}")
    if not args.seeds:
        parser.error("--seeds: give at least one seed")
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    return args


def _load_handheld():
    spec = importlib.util.spec_from_file_location("handheld", HANDHELD)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _world(args: argparse.Namespace) -> list[str]:
    """`add_world_arguments`' options as given, for scripts/handheld.py (which takes the same)."""
    names = {"height": "--height", "width": "--width", "width_mult": "--width-mult", "scenes": "--scenes", "frames": "--frames"}
    return [item for key, flag in names.items() if getattr(args, key) is not None for item in (flag, str(getattr(args, key)))]


def _runs(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    """(name, handheld.py arguments) of every run: per seed, the car and the bike; the name is the
    run's key in handheld.py's results."""
    runs = []
    for seed in args.seeds:
        runs.append((f"street-drive-s{seed}", ["--runs", "street-drive", "--set", f"train.seed={seed}", "--tag", f"s{seed}"]))
        bike = f"bike-every{args.stride}"
        runs.append((f"{bike}-hand-held-s{seed}",
                     ["--runs", bike, "--hand-held", "--set", f"train.seed={seed}", "--tag", f"hand-held-s{seed}"]))
    return runs


def _train(args: argparse.Namespace, name: str, run_args: list[str]) -> None:
    command = [sys.executable, str(HANDHELD), "--out", str(args.out), "--steps", str(args.steps),
               "--every", str(args.every), *run_args, *_world(args)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    log = args.out / f"{name}_{args.steps}.log"
    print(f"{name}: training ({log})", flush=True)
    with open(log, "wb") as handle:
        done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"{name}: scripts/handheld.py failed with exit code {done.returncode}; see {log}")


def table(rows: list[dict]) -> str:
    lines = ["| seed | street-trained Abs Rel | bike-trained Abs Rel | × street | bike spread (half the truth's) | "
             "≤ 1.3× | not collapsed |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(
            f"| {row['seed']} | {row['street_abs_rel']:.3f} | {row['bike_abs_rel']:.3f} | {row['ratio']:.2f} | "
            f"{row['bike_spread']:.2f} ({row['half_truth_spread']:.2f}) | {'yes' if row['ratio_met'] else 'no'} | "
            f"{'yes' if row['spread_met'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(sys.argv[1:] if argv is None else argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = _runs(args)
    started = time.monotonic()
    # Render both worlds here, once: every bike run also reads the car's test scene, and two
    # processes must not render the same folder at once.
    handheld = _load_handheld()
    settings = handheld.pipeline.DemoSettings(
        out=args.out, device="cpu", workers=1, motion_model="free",
        **handheld.pipeline.world_settings(handheld._parse(["--runs", "", *_world(args)]))).resolved()
    handheld._data(settings, "drive", 1)
    handheld._data(settings, "bike", args.stride)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(lambda run: _train(args, *run), runs))
    results = json.loads((args.out / f"handheld_{args.steps}.json").read_text())
    rows = []
    for seed in args.seeds:
        street = results[f"street-drive-s{seed}"]["chosen"]["street"]
        bike_result = results[f"bike-every{args.stride}-hand-held-s{seed}"]
        bike = bike_result["chosen"]["street"]
        ratio = bike["abs_rel"] / street["abs_rel"]
        rows.append({"seed": seed, "street_abs_rel": street["abs_rel"], "bike_abs_rel": bike["abs_rel"], "ratio": ratio,
                     "bike_spread": bike["spread"], "half_truth_spread": bike["gt_spread"] / 2,
                     "ratio_met": bool(ratio <= TARGET_RATIO), "spread_met": bool(bike["spread"] >= bike["gt_spread"] / 2),
                     "street_train_s": results[f"street-drive-s{seed}"]["train_s"], "bike_train_s": bike_result["train_s"]})
    mean = {key: float(np.mean([row[key] for row in rows])) for key in ("street_abs_rel", "bike_abs_rel", "bike_spread",
                                                                       "half_truth_spread")}
    summary = {"steps": args.steps, "stride": args.stride, "seeds": args.seeds, "rows": rows,
               "mean": {**mean, "ratio": mean["bike_abs_rel"] / mean["street_abs_rel"]},
               "wall_s": time.monotonic() - started}
    (args.out / f"bike_to_street_{args.steps}.json").write_text(json.dumps(summary, indent=1))
    print(table(rows))
    m = summary["mean"]
    print(f"mean over {len(rows)} seed(s): street {m['street_abs_rel']:.3f}, bike {m['bike_abs_rel']:.3f}, "
          f"{m['ratio']:.2f}x (target <= {TARGET_RATIO}x), bike spread {m['bike_spread']:.2f} "
          f"(half the truth's {m['half_truth_spread']:.2f}); {summary['wall_s']:.0f} s")
    return summary


if __name__ == "__main__":
    main()
