"""Inference latency per image: the depth network at 128x416, batch 1, eager PyTorch and ONNX Runtime.

The paper reports 10.5 ms per 128x416 image on a GeForce GTX 1080; the target here is at most
40 ms per image on 2 CPU cores. Both runtimes get the same thread count; 2 threads and 1 thread
are both timed, because on a shared, busy machine the two threads of one op often wait for each
other and a single thread is faster. The networks have
random weights (latency does not depend on them) and run in eval mode; the ego-motion network
(one call per 3-frame snippet) is timed too. Each figure is the median over the timed calls,
after warm-up calls.

    .venv/bin/python benchmarks/bench_infer.py [--threads 2 1] [--iterations 30] [--model-width 1.0]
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
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1],
                        help="CPU thread counts to time, each for both runtimes (default: 2 1)")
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
    torch.manual_seed(0)
    depth_net, pose_net = (m.eval() for m in build_models(ModelConfig(args.frames, args.model_width)))
    depth = DepthOutput(depth_net).eval()
    image = torch.rand(1, 3, args.height, args.width)
    stack = torch.rand(1, 3 * args.frames, args.height, args.width)
    rows = []

    def row(metric: str, ms: float, runtime: str, threads: int) -> None:
        setting = f"{args.height}x{args.width}, batch 1, width {args.model_width:g}, {threads} thread(s), CPU"
        verdict = f"; target <= {TARGET_MS:g} ms: {'met' if ms <= TARGET_MS else 'missed'}" if "depth" in metric else ""
        rows.append(dict(benchmark="infer", metric=f"{metric}, {threads} thread(s)", value=ms, unit="ms",
                         notes=f"{runtime}, {setting}, median of {args.iterations}{verdict}"))

    with tempfile.TemporaryDirectory() as tmp:
        paths = None if args.no_onnx else export_onnx(depth_net, pose_net, tmp, args.height, args.width, args.frames)
        for threads in args.threads:
            torch.set_num_threads(threads)
            with torch.inference_mode():
                depth_ms = _median_ms(lambda: depth(image), args.iterations)
                pose_ms = _median_ms(lambda: pose_net(stack), args.iterations)
            row("depth net per image (eager)", depth_ms, "PyTorch eager", threads)
            row("pose net per snippet (eager)", pose_ms, "PyTorch eager", threads)
            if paths is not None:
                rows.extend(_onnx_rows(paths, image, stack, depth, threads, args, row))
    return rows


def _onnx_rows(paths, image, stack, depth, threads, args, row) -> list[dict]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    sessions = {
        key: ort.InferenceSession(str(paths[key]), options, providers=["CPUExecutionProvider"]) for key in ("depth", "pose")
    }
    feeds = {"depth": {"image": image.numpy()}, "pose": {"frames": stack.numpy()}}
    runtime = f"onnxruntime {ort.__version__}"
    for key, metric in (("depth", "depth net per image (ONNX Runtime)"), ("pose", "pose net per snippet (ONNX Runtime)")):
        session, feed = sessions[key], feeds[key]
        row(metric, _median_ms(lambda: session.run(None, feed), args.iterations), runtime, threads)
    with torch.inference_mode():
        want = depth(image).numpy()
    got = sessions["depth"].run(None, feeds["depth"])[0]
    # Relative: depth = 1 / disp magnifies float rounding where the disparity is small.
    return [dict(benchmark="infer", metric=f"ONNX vs eager max relative depth difference, {threads} thread(s)",
                 value=float(np.max(np.abs(got - want) / want)), unit="", notes=runtime)]


def _markdown(rows: list[dict]) -> str:
    lines = ["| metric | value | unit | notes |", "|---|---|---|---|"]
    lines += [f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
