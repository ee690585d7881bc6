"""The demo's figures over several seeds: what `make demo` gives a user, as a mean and a range.

    python benchmarks/demo_seeds.py --out OUT [--seeds 0,1,2] [any `vid2depth demo` flag ...]

Runs `vid2depth demo --seed S --out OUT/seed_S` for each seed in turn (a seed whose report is
there already is read back, not run again, unless this script ran it with other demo flags, which
it refuses; a killed one resumes its training), then writes
`OUT/demo_seeds.md` and `OUT/demo_seeds.json`: for every seed and as the mean and range over the
seeds, the test scene's Abs Rel and δ<1.25 and the test sequence's ATE, alone and as a multiple of
the mean-training-motion baseline, with the steps each model trained, the training precision and
the machine. The README's demo table is this file's output for seeds 0, 1 and 2.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from vid2depth.cli import main as vid2depth

CAP = "80"
"""The depth cap whose metrics are reported (the demo's)."""
METRICS = ("abs_rel", "a1", "ate", "ate_ratio")
FLAGS_FILE = "demo_seeds_flags.json"
"""Beside a seed's demo: the demo flags this script ran it with."""
LABELS = {"abs_rel": "Abs Rel", "a1": "δ<1.25", "ate": "ATE", "ate_ratio": "ATE × baseline"}


def seed_figures(metrics: dict, model: str = "All losses") -> dict:
    """One demo report's figures (`metrics.json` as a dict) for `model`."""
    experiment = metrics["experiments"][model]
    ate = experiment["pose"]["ate_sfmlearner"]["mean"]
    baseline = metrics["baseline"]["pose"]["ate_sfmlearner"]["mean"]
    depth = experiment["depth"]["caps"][CAP]
    return {
        "seed": metrics["settings"]["seed"],
        "steps": experiment["steps"],
        "cut_short": experiment.get("cut_short"),
        "precision": metrics.get("precision", "?"),
        "machine": metrics.get("machine", "?"),
        "abs_rel": depth["abs_rel"],
        "a1": depth["a1"],
        "ate": ate,
        "ate_ratio": ate / baseline,
        "baseline_abs_rel": metrics["baseline"]["depth"]["caps"][CAP]["abs_rel"],
        "baseline_ate": baseline,
    }


def summarize(rows: list[dict]) -> dict:
    """Mean, smallest and largest of every figure of `METRICS` over the seeds' `rows`."""
    if not rows:
        raise ValueError("no seeds to summarize")
    return {name: {"mean": statistics.fmean(r[name] for r in rows), "min": min(r[name] for r in rows),
                   "max": max(r[name] for r in rows)} for name in METRICS}


def _shown(name: str, value: float) -> str:
    return f"{value:.2f}×" if name == "ate_ratio" else f"{value:.4f}" if name == "ate" else f"{value:.3f}"


def markdown(rows: list[dict], summary: dict) -> str:
    """The per-seed table (with each seed's baselines: every seed is another world) and the mean
    [min–max] row."""
    head = ("| seed | steps | " + " | ".join(LABELS[n] for n in METRICS)
            + " | constant depth Abs Rel | mean-motion ATE | machine |")
    lines = [head, "|" + "---|" * (len(METRICS) + 5)]
    for r in rows:
        steps = f"{r['steps']} (cut short)" if r["cut_short"] else str(r["steps"])
        lines.append(f"| {r['seed']} | {steps} | " + " | ".join(_shown(n, r[n]) for n in METRICS)
                     + f" | {r['baseline_abs_rel']:.3f} | {r['baseline_ate']:.4f} | {r['machine']} |")
    cells = [f"{_shown(n, s['mean'])} [{_shown(n, s['min'])}–{_shown(n, s['max'])}]" for n, s in summary.items()]
    lines.append("| mean [range] | | " + " | ".join(cells) + " | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    parser.add_argument("--out", type=Path, required=True, help="folder of the seeds' demos and the tables")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    args, demo_args = parser.parse_known_args(argv)
    if "--seed" in demo_args or "--out" in demo_args:
        parser.error("give the seeds with --seeds and the folder with --out; the other flags go to the demo")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds takes comma-separated integers, got {args.seeds!r}")
    rows = []
    for seed in seeds:
        out = args.out / f"seed_{seed}"
        report, flags = out / "report" / "metrics.json", out / FLAGS_FILE
        if flags.is_file() and json.loads(flags.read_text()) != demo_args:
            raise SystemExit(f"{out} holds the demo of seed {seed} with the flags {json.loads(flags.read_text())}, "
                             f"not {demo_args}: give another --out")
        if not report.is_file():
            print(f"demo seed {seed} -> {out}", flush=True)
            out.mkdir(parents=True, exist_ok=True)
            flags.write_text(json.dumps(demo_args))
            if vid2depth(["demo", "--out", str(out), "--seed", str(seed), *demo_args]) != 0:
                raise SystemExit(f"the demo of seed {seed} failed: see its output above")
        rows.append(seed_figures(json.loads(report.read_text())))
    summary = summarize(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demo_seeds.json").write_text(json.dumps({"seeds": rows, "summary": summary}, indent=2))
    table = markdown(rows, summary)
    (args.out / "demo_seeds.md").write_text(table)
    print(table)
    return {"seeds": rows, "summary": summary}


if __name__ == "__main__":
    main(sys.argv[1:])
