"""Inference time per image: the depth network at 128x416, eager PyTorch (fp32, bf16) and ONNX Runtime (fp32, int8).

The paper reports 10.5 ms per 128x416 image on a GeForce GTX 1080; the target here is at most
30 ms per image (batch 1) on 2 CPU cores. Four runtimes, at batch 1 and batch 8, each at 2 and
1 threads (on a shared, busy machine the two threads of one op often wait for each other):

- eager fp32 and eager bf16: `vid2depth.precision.InferenceNet`, as `infer` and `evaluate`
  run the networks (channels_last; bf16 has bfloat16 weights), under `torch.inference_mode`;
- ONNX Runtime fp32 (`export`) and int8 (`export --int8`, calibrated on frames rendered from
  the synthetic world), graph optimisation level "all", one inter-op thread.

The networks have random weights (time does not depend on them) and run in eval mode; the
ego-motion network (one call per 3-frame snippet) is timed at batch 1. Each figure is the
median over the timed calls, after warm-up calls; the four depth runtimes take turns call by call,
so that a change of a shared machine's load falls on all of them alike. Speed-ups are against eager fp32 at the same
batch and thread count, in the same run. The depth differences against eager fp32 are medians
over the pixels of random images (accuracy on the synthetic world's scenes: docs/findings.md, "Precision and speed").

    .venv/bin/python benchmarks/bench_infer.py [--threads 2 1] [--batches 1 8] [--iterations 20] [--no-onnx]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from vid2depth.config import ModelConfig
from vid2depth.eval.export import DepthOutput, export_onnx, synthetic_calibration_frames
from vid2depth.eval.infer import images_to_tensor
from vid2depth.models import build_models
from vid2depth.precision import InferenceNet

WARMUP = 3
TARGET_MS = 30.0


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--model-width", type=float, default=1.0, help="channel multiplier")
    parser.add_argument("--iterations", type=int, default=20,
                        help="timed calls at batch 1 after warm-up (batch B: iterations / B, at least 3)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1],
                        help="CPU thread counts to time, each for every runtime (default: 2 1)")
    parser.add_argument("--no-onnx", action="store_true", help="time eager PyTorch only")
    parser.add_argument("--device", default="cpu", help="device of the eager networks (ONNX Runtime: the CPU)")
    return parser.parse_args(list(argv))


def _median_ms(fn: Callable[[], object], iterations: int) -> float:
    return _interleaved_median_ms({"": fn}, iterations)[""]


def _interleaved_median_ms(fns: dict[str, Callable[[], object]], iterations: int) -> dict[str, float]:
    """Median milliseconds per call of each function, the functions taking turns call by call, so
    that a change of a shared machine's load falls on all of them alike."""
    for fn in fns.values():
        for _ in range(WARMUP):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(iterations):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: 1000.0 * statistics.median(t) for name, t in times.items()}


def _ort_session(path, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    args = _parse(argv or [])
    device = torch.device(args.device)
    torch.manual_seed(0)
    depth_net, pose_net = (m.eval() for m in build_models(ModelConfig(args.frames, args.model_width)))
    eager = {
        name: (InferenceNet(DepthOutput(depth_net), name).to(device), InferenceNet(pose_net, name).to(device))
        for name in ("fp32", "bf16")
    }
    generator = torch.Generator().manual_seed(1)
    images = {b: torch.rand(b, 3, args.height, args.width, generator=generator) for b in args.batches}
    stack = torch.rand(1, 3 * args.frames, args.height, args.width, generator=generator).to(device)
    rows = []

    def row(metric: str, value: float, unit: str, notes: str) -> None:
        rows.append(dict(benchmark="infer", metric=metric, value=value, unit=unit, notes=notes))

    with tempfile.TemporaryDirectory() as tmp:
        runtimes: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
        onnx_version = ""
        if not args.no_onnx:
            import onnxruntime as ort

            onnx_version = f"onnxruntime {ort.__version__}"
            frames = synthetic_calibration_frames(args.height, args.width)
            calibration = images_to_tensor(frames, args.height, args.width).numpy()
            paths = export_onnx(depth_net, pose_net, tmp, args.height, args.width, args.frames, calibration)
        for threads in args.threads:
            torch.set_num_threads(threads)
            # Copies to and from the device included, as `infer` pays them (and they synchronise CUDA).
            runtimes = {f"eager {name}": (lambda x, net=nets[0]: net(torch.from_numpy(x).to(device)).cpu().numpy())
                        for name, nets in eager.items()}
            if not args.no_onnx:
                for name, key in (("ONNX Runtime fp32", "depth"), ("ONNX Runtime int8", "depth_int8")):
                    session = _ort_session(paths[key], threads)
                    runtimes[name] = lambda x, session=session: session.run(None, {"image": x})[0]
            for batch in args.batches:
                x = images[batch].numpy()
                iterations = max(3, args.iterations // batch)
                with torch.inference_mode():
                    calls = {name: (lambda run=run: run(x)) for name, run in runtimes.items()}
                    per_image = {name: ms / batch for name, ms in _interleaved_median_ms(calls, iterations).items()}
                    outputs = {name: run(x) for name, run in runtimes.items()}
                setting = f"{args.height}x{args.width}, width {args.model_width:g}, batch {batch}, {threads} thread(s)"
                for name, ms in per_image.items():
                    verdict = f"; target <= {TARGET_MS:g} ms: {'met' if ms <= TARGET_MS else 'missed'}" if batch == 1 else ""
                    runtime = onnx_version if name.startswith("ONNX") else f"torch {torch.__version__}, {device}"
                    row(f"depth ms per image, {name}, batch {batch}, {threads} thread(s)", ms, "ms",
                        f"{runtime}, {setting}, median of {iterations}; {_load()}{verdict}")
                for name, ms in per_image.items():
                    if name == "eager fp32":
                        continue
                    difference = float(np.median(np.abs(outputs[name] - outputs["eager fp32"]) / outputs["eager fp32"]))
                    row(f"depth speed-up over eager fp32, {name}, batch {batch}, {threads} thread(s)",
                        per_image["eager fp32"] / ms, "x", f"same run; median relative depth difference {difference:.2g}")
            with torch.inference_mode():
                for name, (_, pose) in eager.items():
                    ms = _median_ms(lambda: pose(stack).cpu(), args.iterations)
                    row(f"pose ms per snippet, eager {name}, {threads} thread(s)", ms, "ms",
                        f"{args.height}x{args.width}, width {args.model_width:g}, batch 1; {_load()}")
            if not args.no_onnx:
                session, feed = _ort_session(paths["pose"], threads), {"frames": stack.numpy()}
                ms = _median_ms(lambda: session.run(None, feed), args.iterations)
                row(f"pose ms per snippet, ONNX Runtime fp32, {threads} thread(s)", ms, "ms",
                    f"{onnx_version}, {args.height}x{args.width}, width {args.model_width:g}, batch 1; {_load()}")
    return rows


def _load() -> str:
    return f"load average {os.getloadavg()[0]:.1f}"


def _markdown(rows: list[dict]) -> str:
    lines = ["| metric | value | unit | notes |", "|---|---|---|---|"]
    lines += [f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
