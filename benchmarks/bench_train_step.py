"""Seconds per training step with all 2D losses, in fp32 and bf16, and where the time goes.

Two settings, each in every precision of `--precision` (default fp32 and bf16, in the same run,
with the bf16 speed-up as a ratio): the paper's (128x416, batch 4, 3-frame sequences,
full-width networks) and the demo's (64x208, width 0.25); reconstruction + SSIM + smoothness
(no ICP). One step is: DepthNet on all frames of the batch (one call on the `(B N, 3, H, W)`
stack), PoseNet on the frame stack, both under the precision's autocast as in training,
`compute_losses` in float32, backward, the trainer's (fused) Adam update. The precisions take
turns step by step in one process and each figure is a median over the steps, so that the load
of a shared machine falls on both alike. Beside each setting, the data loader's
examples per second (rendered synthetic frames in the training format, augmentations on,
`data.num_workers` workers, measured alone), so that a faster step can be seen not to starve.

How the parts are measured: explicit wall-clock timing around each phase of a real step (on CUDA
with a synchronize before every reading). Warping is the time spent inside `inverse_warp` during
`compute_losses`, measured by wrapping that function for the run; "losses" is the rest of
`compute_losses` (resizing, SSIM, smoothness, reductions). The backward pass of every part is
lumped into "backward", since autograd runs it as one graph.

    .venv/bin/python benchmarks/bench_train_step.py [--settings paper demo] [--precision fp32 bf16] [--steps 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

import vid2depth.losses.total as total
from vid2depth.config import DataConfig, LossConfig, ModelConfig, TrainConfig
from vid2depth.models import build_models
from vid2depth.precision import RESOLVED, autocast
from vid2depth.training.trainer import make_optimizer

PARTS = ("depth net forward", "pose net forward", "warping", "losses", "backward", "optimizer step")
SETTINGS = {
    "paper": dict(height=128, width=416, model_width=1.0),
    "demo": dict(height=64, width=208, model_width=0.25),
}
"""Frame size and network width of each setting; both use batch 4 and 3 frames."""


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--precision", nargs="+", choices=RESOLVED, default=list(RESOLVED))
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5, help="timed steps per precision, after one warm-up step each")
    parser.add_argument("--no-loader", action="store_true", help="skip the data loader's rate")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    return parser.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    args = _parse(argv or [])
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    rows = []
    for name in args.settings:
        setting = SETTINGS[name]
        step_rows, per_step = _measure(args, **setting)
        rows += step_rows
        label = f"{setting['height']}x{setting['width']}, width {setting['model_width']:g} ({name})"
        if "fp32" in per_step and "bf16" in per_step:
            rows.append(dict(benchmark="train_step", metric=f"bf16 speed-up over fp32, {label}",
                             value=per_step["fp32"] / per_step["bf16"], unit="x",
                             notes=f"median seconds per step fp32 / bf16, steps interleaved in one process; {_load()}"))
        if not args.no_loader:
            rate = _loader_rate(setting["height"], setting["width"], args.batch)
            fastest = min(per_step.values())
            rows.append(dict(benchmark="train_step", metric=f"data loader examples/s, {label}", value=rate,
                             unit="examples/s", notes=f"{DataConfig.num_workers} workers, augmentations on, alone; "
                             f"the fastest step above consumes {args.batch / fastest:.1f} examples/s"))
    return rows


def _load() -> str:
    return f"load average {os.getloadavg()[0]:.1f}"


def _loader_rate(height: int, width: int, batch: int, batches: int = 10) -> float:
    """Examples per second the training data loader delivers at this frame size."""
    from vid2depth.data.dataset import EpochBatchSampler, ExampleDataset, make_loader
    from vid2depth.data.synthetic import SynthSettings, generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        generate_dataset(root, SynthSettings(height=height, width=width), num_scenes=2, frames_per_scene=24,
                         num_test_scenes=0, progress=False, workers=2)
        data = DataConfig(roots=(str(root),), height=height, width=width)
        dataset = ExampleDataset(data, data.train_split, augment=True, seed=0, load_depth=False)
        sampler = EpochBatchSampler(len(dataset), batch, 0, shuffle=True, drop_last=True)
        examples, start = 0, None
        for epoch in range(batches * batch // len(dataset) + 2):
            dataset.set_epoch(epoch)
            sampler.set_epoch(epoch, 0)
            for item in make_loader(dataset, sampler, data.num_workers, pin_memory=False):
                if start is None:  # the first batch pays for starting the workers
                    start = time.perf_counter()
                    continue
                examples += item["images"].shape[0]
        return examples / (time.perf_counter() - start)


def _measure(args: argparse.Namespace, height: int, width: int, model_width: float) -> tuple[list[dict], dict[str, float]]:
    """Rows of one setting in every precision, and each precision's median seconds per step.

    The precisions take turns step by step in this one process, so that a change of the machine's
    load (it is shared) falls on all of them alike; the figures are medians over the steps.
    """
    device = torch.device(args.device)
    B, N, H, W = args.batch, args.frames, height, width
    cfg = LossConfig(icp_weight=0.0)
    torch.manual_seed(0)
    images = [torch.rand(B, 3, H, W, device=device) for _ in range(N)]
    # KITTI's intrinsics relative to the image size (fx ~ 241, fy ~ 246 px at 128x416).
    K = torch.tensor([[0.58 * W, 0, (W - 1) / 2], [0, 1.92 * H, (H - 1) / 2], [0, 0, 1.0]], device=device)
    K = K.expand(B, 3, 3)

    def make_step(precision: str) -> Callable[[dict[str, float]], None]:
        torch.manual_seed(0)
        depth_net, pose_net = (m.to(device).train() for m in build_models(ModelConfig(N, model_width)))
        # The trainer's optimizer (fused Adam) with its default settings.
        optimizer = make_optimizer([*depth_net.parameters(), *pose_net.parameters()], TrainConfig())

        def step(seconds: dict[str, float]) -> None:
            cpu0 = time.process_time()
            t0 = _now(device)
            # As in training (forward_losses): the networks under autocast, their outputs in float32.
            with autocast(precision, device):
                stacked = depth_net(torch.cat(images))  # scale s: (N B, 1, H / 2^s, W / 2^s)
            disps = [list(frame) for frame in zip(*(d.float().chunk(N) for d in stacked))]  # [frame][scale]
            t1 = _now(device)
            with autocast(precision, device):
                egomotion = pose_net(torch.cat(images, dim=1))
            egomotion = egomotion.float()
            t2 = _now(device)
            warping = seconds["warping"]
            loss, _, _ = total.compute_losses(images, disps, egomotion, K, cfg)
            t3 = _now(device)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            t4 = _now(device)
            optimizer.step()
            t5 = _now(device)
            seconds["depth net forward"] += t1 - t0
            seconds["pose net forward"] += t2 - t1
            seconds["losses"] += t3 - t2 - (seconds["warping"] - warping)
            seconds["backward"] += t4 - t3
            seconds["optimizer step"] += t5 - t4
            seconds["step"] += t5 - t0
            seconds["cpu"] += time.process_time() - cpu0

        return step

    steps = {precision: make_step(precision) for precision in args.precision}
    timings: dict[str, list[dict[str, float]]] = {precision: [] for precision in steps}
    real_warp = total.inverse_warp
    try:
        for repetition in range(args.steps + 1):  # the first round warms up allocator, kernels, thread pools
            for precision, step in steps.items():
                seconds: dict[str, float] = defaultdict(float)
                total.inverse_warp = _timed(device, seconds, "warping", real_warp)
                step(seconds)
                if repetition > 0:
                    timings[precision].append(seconds)
    finally:
        total.inverse_warp = real_warp

    rows, per_step, per_cpu = [], {}, {}
    for precision, measured in timings.items():
        label = f"{H}x{W}, width {model_width:g}, {precision}"
        per_step[precision] = statistics.median(t["step"] for t in measured)
        setting = (
            f"batch {B}, {N} frames, 2D losses, {args.device}, {torch.get_num_threads()} threads, "
            f"median of {args.steps}, interleaved with {', '.join(p for p in steps if p != precision) or 'nothing'}; {_load()}"
        )
        rows.append(dict(benchmark="train_step", metric=f"seconds per step, {label}", value=per_step[precision],
                         unit="s", notes=setting))
        cpu = statistics.median(t["cpu"] for t in measured)
        per_cpu[precision] = cpu
        rows.append(dict(benchmark="train_step", metric=f"CPU seconds per step, {label}", value=cpu, unit="s",
                         notes="this process's CPU time, all threads (median); steadier than wall time on a busy "
                         "machine with 1 thread, inflated by waiting threads with more"))
        for part in PARTS:
            seconds = statistics.median(t[part] for t in measured)
            rows.append(
                dict(
                    benchmark="train_step",
                    metric=f"share: {part}, {label}",
                    value=100 * seconds / per_step[precision],
                    unit="%",
                    notes=f"{seconds:.3f} s per step (median)",
                )
            )
    if "fp32" in per_cpu and "bf16" in per_cpu:
        rows.append(dict(benchmark="train_step", metric=f"bf16 speed-up over fp32 in CPU time, {H}x{W}, width {model_width:g}",
                         value=per_cpu["fp32"] / per_cpu["bf16"], unit="x", notes=f"median CPU seconds per step fp32 / bf16; {_load()}"))
    return rows, per_step


def _now(device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _timed(device: torch.device, seconds: dict[str, float], part: str, fn: Callable) -> Callable:
    """`fn`, adding the wall-clock seconds of each call to `seconds[part]`."""

    def wrapper(*args, **kwargs):
        start = _now(device)
        out = fn(*args, **kwargs)
        seconds[part] += _now(device) - start
        return out

    return wrapper


def _markdown(rows: list[dict]) -> str:
    lines = ["| metric | value | unit | notes |", "|---|---|---|---|"]
    lines += [f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
