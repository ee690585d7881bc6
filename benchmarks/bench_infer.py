"""Inference latency per image: the depth network at 128x416, batch 1, eager PyTorch and ONNX Runtime.

The paper reports 10.5 ms per 128x416 image on a GeForce GTX 1080; the target here is at most
40 ms per image on 2 CPU cores. Both runtimes get the same thread count. The networks have
random weights (latency does not depend on them) and run in eval mode; the ego-motion network
(one call per 3-frame snippet) is timed too. Each figure is the median over the timed calls,
after warm-up calls.

    .venv/bin/python benchmarks/bench_infer.py [--threads 2] [--iterations 30] [--model-width 1.0]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from vid2depth.config import ModelConfig
from vid2depth.eval.export import DepthOutput, export_onnx
from vid2depth.models import build_models

WARMUP = 3
TARGET_MS = 40.0


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--model-width", type=float, default=1.0, help="channel multiplier")
    parser.add_argument("--iterations", type=int, default=30, help="timed calls after warm-up")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads for both runtimes")
    parser.add_argument("--no-onnx", action="store_true", help="time eager PyTorch only")
    return parser.parse_args(list(argv))


def _median_ms(fn: Callable[[], object], iterations: int) -> float:
    for _ in range(WARMUP):
        fn()
    times = []
    for _ in range(iterations):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    args = _parse(argv or [])
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    depth_net, pose_net = (m.eval() for m in build_models(ModelConfig(args.frames, args.model_width)))
    depth = DepthOutput(depth_net).eval()
    image = torch.rand(1, 3, args.height, args.width)
    stack = torch.rand(1, 3 * args.frames, args.height, args.width)
    setting = f"{args.height}x{args.width}, batch 1, width {args.model_width:g}, {args.threads} threads, CPU"
    rows = []

    def row(metric: str, ms: float, runtime: str) -> None:
        verdict = f"; target <= {TARGET_MS:g} ms: {'met' if ms <= TARGET_MS else 'missed'}" if "depth" in metric else ""
        rows.append(dict(benchmark="infer", metric=metric, value=ms, unit="ms",
                         notes=f"{runtime}, {setting}, median of {args.iterations}{verdict}"))

    with torch.inference_mode():
        row("depth net per image (eager)", _median_ms(lambda: depth(image), args.iterations), "PyTorch eager")
        row("pose net per snippet (eager)", _median_ms(lambda: pose_net(stack), args.iterations), "PyTorch eager")
    if not args.no_onnx:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        options.inter_op_num_threads = 1
        with tempfile.TemporaryDirectory() as tmp:
            paths = export_onnx(depth_net, pose_net, tmp, args.height, args.width, args.frames)
            sessions = {
                key: ort.InferenceSession(str(paths[key]), options, providers=["CPUExecutionProvider"])
                for key in ("depth", "pose")
            }
        feeds = {"depth": {"image": image.numpy()}, "pose": {"frames": stack.numpy()}}
        for key, metric in (("depth", "depth net per image (ONNX Runtime)"), ("pose", "pose net per snippet (ONNX Runtime)")):
            session, feed = sessions[key], feeds[key]
            row(metric, _median_ms(lambda: session.run(None, feed), args.iterations), f"onnxruntime {ort.__version__}")
        with torch.inference_mode():
            want = depth(image).numpy()
        got = sessions["depth"].run(None, feeds["depth"])[0]
        # Relative: depth = 1 / disp magnifies float rounding where the disparity is small.
        rows.append(dict(benchmark="infer", metric="ONNX vs eager max relative depth difference",
                         value=float(np.max(np.abs(got - want) / want)), unit="", notes=setting))
    return rows


def _markdown(rows: list[dict]) -> str:
    lines = ["| metric | value | unit | notes |", "|---|---|---|---|"]
    lines += [f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
