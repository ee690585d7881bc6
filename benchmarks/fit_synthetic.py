"""`vid2depth fit` on synthetic videos with ground truth: a 16:9 hand-held ride and a drive (issue #37).

Not part of `make bench`: each video trains for `--budget` seconds. For each `--motions` entry it:

1. renders one scene of the synthetic street (`vid2depth synth --motion M --video`) at `--height`
   x `--width` (default 360x640, 16:9), `--frames` frames; the fit sees only its `video.mp4`;
2. runs `vid2depth fit VIDEO --out OUT/fit_M --budget B` with no other flag, as a user would
   (`--hfov` is added with `--known-camera`);
3. scores the fit's depth of every frame against the truth (`vid2depth.fit.score_depth`:
   median-scaled per frame, at the truth's size, 80 m cap), beside a constant map's score;
4. runs `vid2depth infer` on the same checkpoint with each `--shape` (native, squash, and crops
   where the fit trained on crops) and scores each the same way;
5. compares the fit's fused cloud with the truth's (`vid2depth.eval.fuse`): the ground-truth depth
   of the same frames moved by the ground-truth poses, one global scale fitted; the median distance
   is given as a share of the truth's median depth.

Writes OUT/fit_synthetic.json and OUT/fit_synthetic.md; a finished step (world, fit, infer) is
reused when the command runs again.

    .venv/bin/python benchmarks/fit_synthetic.py [--out runs/fit_synthetic] [--motions bike,drive]
        [--budget 600] [--steps N] [--frames 300] [--height 360 --width 640] [--known-camera]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vid2depth.data.synthetic.dataset import load_sequence
from vid2depth.eval.fuse import fuse_point_cloud, scale_aligned_distance
from vid2depth.eval.visualize import read_ply
from vid2depth.fit import score_depth
from vid2depth.precision import cpu_description

SCENE = "train_000"
"""The rendered scene whose video the fit gets."""
HFOV = {"bike": 50.9, "handheld": 50.9, "drive": 81.0}
"""The synthetic camera's field of view per motion (`vid2depth synth --help`), for `--known-camera`."""
CLOUD_SAMPLE = 50_000
"""Points of the fit's cloud compared with the truth's."""


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/fit_synthetic"))
    parser.add_argument("--motions", default="bike,drive", help="comma-separated synth --motion values")
    parser.add_argument("--budget", type=float, default=600.0, help="fit --budget seconds (default 600)")
    parser.add_argument("--steps", type=int, default=None, help="fit --steps (default: the budget alone)")
    parser.add_argument("--frames", type=int, default=300, help="frames of the video (default 300)")
    parser.add_argument("--height", type=int, default=360, help="video height (default 360)")
    parser.add_argument("--width", type=int, default=640, help="video width (default 640)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--known-camera", action="store_true",
                        help="give the fit the camera's --hfov (default: the fit learns it)")
    parser.add_argument("--fit-args", default="", help="extra arguments for vid2depth fit, one string")
    args = parser.parse_args(argv)
    args.motions = [m for m in args.motions.split(",") if m]
    return args


def _run(command: list[str], log: Path) -> float:
    started = time.monotonic()
    with open(log, "w") as stream:
        done = subprocess.run(command, stdout=stream, stderr=subprocess.STDOUT)
    if done.returncode:
        raise SystemExit(f"{' '.join(command)} failed ({done.returncode}); see {log}")
    return time.monotonic() - started


def _world(args: argparse.Namespace, motion: str) -> Path:
    root = args.out / f"world_{motion}_{args.height}x{args.width}_{args.frames}f_seed{args.seed}"
    if not (root / "sequences" / SCENE / "video.mp4").is_file():
        command = [sys.executable, "-m", "vid2depth", "synth", "--out", str(root), "--motion", motion,
                   "--scenes", "1", "--val-scenes", "1", "--test-scenes", "1", "--frames", str(args.frames),
                   "--height", str(args.height), "--width", str(args.width), "--seed", str(args.seed), "--video",
                   "--workers", "2", "--overwrite"]
        args.out.mkdir(parents=True, exist_ok=True)
        _run(command, args.out / f"world_{motion}.log")
    return root


def _cloud_distance(fit_dir: Path, name: str, truth, stride: int, cloud_every: int) -> dict | None:
    """The fit's fused cloud against the truth's fused the same way (every `stride * cloud_every` frame)."""
    summary = json.loads((fit_dir / name / "summary.json").read_text())
    cloud = summary["outputs"].get("fused_cloud")
    if not cloud:
        return None
    points, _ = read_ply(cloud)
    frames = np.arange(0, len(truth.frames), stride)
    trajectory = np.linalg.inv(truth.poses[frames[0]])[None] @ truth.poses[frames]
    gt_points, _ = fuse_point_cloud(truth.depths[frames], truth.frames[frames], truth.K, trajectory, every=cloud_every)
    # A fixed sample of the fit's points: the scale search queries every point about 25 times.
    sample = np.random.default_rng(0).choice(len(points), min(len(points), CLOUD_SAMPLE), replace=False)
    distance = scale_aligned_distance(points[sample], gt_points)
    median_depth = float(np.median(truth.depths[truth.depths > 0]))
    return {"median_distance_m": distance, "share_of_median_depth": distance / median_depth,
            "points": int(len(points)), "points_compared": int(len(sample)), "truth_points": int(len(gt_points))}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    rows = []
    for motion in args.motions:
        world = _world(args, motion)
        truth = load_sequence(world / "sequences" / SCENE)
        video = world / "sequences" / SCENE / "video.mp4"
        fit_dir = args.out / f"fit_{motion}{'_known' if args.known_camera else ''}"
        command = [sys.executable, "-m", "vid2depth", "fit", str(video), "--out", str(fit_dir),
                   "--budget", f"{args.budget:g}", *(["--steps", str(args.steps)] if args.steps else []),
                   *(["--hfov", str(HFOV[motion])] if args.known_camera else []), *args.fit_args.split()]
        if not (fit_dir / "report.html").is_file():
            print(f"{motion}: {' '.join(command[2:])}", flush=True)
            _run([*command, "--overwrite"], args.out / f"{fit_dir.name}.log")
        record = json.loads((fit_dir / "fit.json").read_text())
        name = next(iter(record["outputs"]["inputs"]))
        scores = {"fit": score_depth(fit_dir / name / "depth", list(truth.depths))}
        checkpoint = record["outputs"]["checkpoint"]
        shapes = ["native", "squash"] + (["crops"] if record["choices"]["crops"] == "three" else [])
        for shape in shapes:
            infer_dir = args.out / f"infer_{fit_dir.name}_{shape}"
            if not (infer_dir / "summary.json").is_file():
                _run([sys.executable, "-m", "vid2depth", "infer", str(video), "--checkpoint", checkpoint,
                      "--out", str(infer_dir), "--shape", shape, "--overwrite"], args.out / f"{infer_dir.name}.log")
            scores[shape] = score_depth(infer_dir / "depth", list(truth.depths))
            scores[shape]["output_size"] = json.loads((infer_dir / "summary.json").read_text()).get("output_size")
        stride = int(record["choices"]["strides"][name])
        row = {"motion": motion, "video": f"{args.width}x{args.height}, {args.frames} frames",
               "recipe": record["choices"]["recipe"], "recipe_reason": record["choices"]["recipe_reason"],
               "stride": stride, "training_size": [record["choices"]["height"], record["choices"]["width"]],
               "crops": record["choices"]["crops"], "learned_camera": record["choices"]["learn_intrinsics"],
               "steps": record["training"]["steps"], "seconds": record["timings_s"],
               "collapse_warning": record["training"].get("collapse_warning"), "scores": scores,
               "intrinsics": record["outputs"].get("intrinsics"), "true_K": truth.K.tolist(),
               "cloud": _cloud_distance(fit_dir, name, truth, stride, 1)}
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("motion", "recipe", "steps", "scores", "cloud")}, default=str), flush=True)
    machine = f"{cpu_description()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"
    (args.out / "fit_synthetic.json").write_text(json.dumps({"machine": machine, "rows": rows}, indent=2) + "\n")
    lines = [f"Machine: {machine}", "",
             "| video | recipe | stride | training frames | steps | train s | Abs Rel (fit) | constant map | "
             "native | squash | crops | cloud: median distance / median depth | collapse |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["scores"]
        crops = f"{s['crops']['abs_rel']:.3f}" if "crops" in s else "–"
        cloud = f"{r['cloud']['share_of_median_depth']:.3f}" if r["cloud"] else "–"
        lines.append(f"| {r['motion']} {r['video']} | {r['recipe']} | {r['stride']} | "
                     f"{r['training_size'][0]}x{r['training_size'][1]} {r['crops']} | {r['steps']} | "
                     f"{r['seconds'].get('train', 0):.0f} | {s['fit']['abs_rel']:.3f} | {s['fit']['constant_abs_rel']:.3f} | "
                     f"{s['native']['abs_rel']:.3f} | {s['squash']['abs_rel']:.3f} | {crops} | {cloud} | "
                     f"{'yes' if r['collapse_warning'] else 'no'} |")
    (args.out / "fit_synthetic.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
