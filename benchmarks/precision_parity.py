"""Accuracy of bf16 and int8 against fp32 at the demo's setting (not a speed benchmark: `make
bench` does not run it; it takes about 15 minutes on 2 busy cores).

1. Training parity: the demo's data and config (`vid2depth.demo.pipeline`, seed 0, every loss)
   trained for `--steps` steps in fp32 and in bf16, no time budget; the median-scaled Abs Rel
   of each run's best checkpoint on the demo's held-out test scene.
2. Inference parity: the fp32-trained model on the same scene in eager fp32, eager bf16 and
   ONNX Runtime int8 (`export --int8`, calibrated on frames rendered from the synthetic world).

    .venv/bin/python benchmarks/precision_parity.py [--steps 400] [--out /tmp/precision_parity] [--threads 1] [--seed 0]
        [--height 64 --width 208 --width-mult 0.25 --scenes 10 --frames 60]

A run folder that already holds a run is continued (so a second call with more steps extends
both runs). The world's size options (`vid2depth demo`'s) default to the demo's CPU world; the
smoke test passes a tiny one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vid2depth.demo.pipeline import (
    MAX_DEPTH, DemoSettings, Experiment, add_world_arguments, evaluate_test_scene, experiment_config, held_out_frames,
    world_dataset, world_settings,
)
from vid2depth.eval.depth import evaluate_depth_arrays
from vid2depth.eval.export import export_onnx, synthetic_calibration_frames
from vid2depth.eval.infer import images_to_tensor
from vid2depth.training.checkpoint import load_models
from vid2depth.training.trainer import train


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--out", type=Path, default=Path("/tmp/precision_parity"))
    parser.add_argument("--threads", type=int, default=1, help="CPU threads (1 is faster on a busy machine)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the weights and the data order (the world stays seed 0); one --out per seed")
    add_world_arguments(parser)
    return parser.parse_args(list(argv))


def _int8_abs_rel(checkpoint: str, data_root: Path, out: Path) -> float:
    import onnxruntime as ort

    depth_net, pose_net, config = load_models(checkpoint, "cpu")
    height, width = config.data.height, config.data.width
    calibration = images_to_tensor(synthetic_calibration_frames(height, width), height, width).numpy()
    paths = export_onnx(depth_net, pose_net, out, height, width, config.model.num_frames, calibration)
    session = ort.InferenceSession(str(paths["depth_int8"]), providers=["CPUExecutionProvider"])
    frames, gts, _ = held_out_frames(data_root)
    images = images_to_tensor(frames, height, width).numpy()
    preds = np.concatenate([session.run(None, {"image": images[i : i + 8]})[0][:, 0] for i in range(0, len(images), 8)])
    return evaluate_depth_arrays(list(gts), list(preds), (MAX_DEPTH,), crop=None)["caps"][f"{MAX_DEPTH:g}"]["abs_rel"]


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(args.threads)
    settings = DemoSettings(out=args.out, device="cpu", motion_model="free", **world_settings(args)).resolved()
    root = world_dataset(settings, "street", "drive")
    cap = f"{MAX_DEPTH:g}"
    results: dict = {"steps": args.steps, "train": {}, "infer": {}}
    for precision in ("fp32", "bf16"):
        config = experiment_config(dataclasses.replace(settings, precision=precision), Experiment(root, "street"))
        config = config.with_overrides([f"train.max_steps={args.steps}", "train.time_budget_s=null", f"train.seed={args.seed}"])
        run = args.out / "runs" / precision
        train(config, run, resume=(run / "checkpoints" / "last.pt").is_file())
        results["train"][precision] = evaluate_test_scene(run, root, "cpu", precision)["depth"]["caps"][cap]["abs_rel"]
    fp32_run = args.out / "runs" / "fp32"
    for precision in ("fp32", "bf16"):
        results["infer"][precision] = evaluate_test_scene(fp32_run, root, "cpu", precision)["depth"]["caps"][cap]["abs_rel"]
    checkpoint = evaluate_test_scene(fp32_run, root, "cpu", "fp32")["checkpoint"]
    results["infer"]["int8 (ONNX Runtime)"] = _int8_abs_rel(checkpoint, root, args.out / "onnx")
    for kind in ("train", "infer"):
        base = results[kind]["fp32"]
        for name, value in results[kind].items():
            print(f"{kind} {name}: Abs Rel {value:.4f} ({100 * (value - base) / base:+.1f} % vs fp32)")
    (args.out / "parity.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    main()
