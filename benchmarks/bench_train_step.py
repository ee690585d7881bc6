"""Seconds per training step with all 2D losses, and where the time goes.

The paper's setting by default: 128x416, batch 4, 3-frame sequences, full-width networks,
reconstruction + SSIM + smoothness (no ICP). One step is: DepthNet on all frames of the batch
(one call on the `(B N, 3, H, W)` stack), PoseNet on the frame stack, `compute_losses`,
backward, Adam update.

How the parts are measured: explicit wall-clock timing around each phase of a real step (on CUDA
with a synchronize before every reading). Warping is the time spent inside `inverse_warp` during
`compute_losses`, measured by wrapping that function for the run; "losses" is the rest of
`compute_losses` (resizing, SSIM, smoothness, reductions). The backward pass of every part is
lumped into "backward", since autograd runs it as one graph.

    .venv/bin/python benchmarks/bench_train_step.py [--steps 3] [--model-width 1.0] [--threads 1] ...
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence

import torch

import vid2depth.losses.total as total
from vid2depth.config import LossConfig, ModelConfig
from vid2depth.models import build_models

PARTS = ("depth net forward", "pose net forward", "warping", "losses", "backward", "optimizer step")


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--model-width", type=float, default=1.0, help="channel multiplier")
    parser.add_argument("--steps", type=int, default=3, help="timed steps, after one warm-up step")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    return parser.parse_args(list(argv))


class _Clock:
    """Accumulates wall-clock seconds per named part."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds: dict[str, float] = defaultdict(float)

    def now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def timed(self, part: str, fn: Callable) -> Callable:
        def wrapper(*args, **kwargs):
            start = self.now()
            out = fn(*args, **kwargs)
            self.seconds[part] += self.now() - start
            return out

        return wrapper


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    args = _parse(argv or [])
    device = torch.device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    depth_net, pose_net = (m.to(device).train() for m in build_models(ModelConfig(args.frames, args.model_width)))
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=2e-4, betas=(0.9, 0.999))
    cfg = LossConfig(icp_weight=0.0)
    B, N, H, W = args.batch, args.frames, args.height, args.width
    images = [torch.rand(B, 3, H, W, device=device) for _ in range(N)]
    # KITTI's intrinsics relative to the image size (fx ~ 241, fy ~ 246 px at 128x416).
    K = torch.tensor([[0.58 * W, 0, (W - 1) / 2], [0, 1.92 * H, (H - 1) / 2], [0, 0, 1.0]], device=device)
    K = K.expand(B, 3, 3)

    def step(clock: _Clock) -> None:
        t0 = clock.now()
        stacked = depth_net(torch.cat(images))  # scale s: (N B, 1, H / 2^s, W / 2^s)
        disps = [list(frame) for frame in zip(*(d.chunk(N) for d in stacked))]  # [frame][scale]
        t1 = clock.now()
        egomotion = pose_net(torch.cat(images, dim=1))
        t2 = clock.now()
        loss, _, _ = total.compute_losses(images, disps, egomotion, K, cfg)
        t3 = clock.now()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t4 = clock.now()
        optimizer.step()
        t5 = clock.now()
        clock.seconds["depth net forward"] += t1 - t0
        clock.seconds["pose net forward"] += t2 - t1
        clock.seconds["losses"] += t3 - t2  # warping is subtracted below
        clock.seconds["backward"] += t4 - t3
        clock.seconds["optimizer step"] += t5 - t4

    real_warp = total.inverse_warp
    clock = _Clock(device)
    step(clock)  # warm-up: allocator, kernels, thread pools
    clock = _Clock(device)
    total.inverse_warp = clock.timed("warping", real_warp)
    try:
        start = clock.now()
        for _ in range(args.steps):
            step(clock)
        elapsed = clock.now() - start
    finally:
        total.inverse_warp = real_warp
    clock.seconds["losses"] -= clock.seconds["warping"]

    setting = (
        f"{H}x{W}, batch {B}, {N} frames, width {args.model_width:g}, 2D losses, {args.device}, "
        f"{torch.get_num_threads()} threads, mean of {args.steps}"
    )
    per_step = elapsed / args.steps
    rows = [dict(benchmark="train_step", metric="seconds per step", value=per_step, unit="s", notes=setting)]
    for part in PARTS:
        seconds = clock.seconds[part] / args.steps
        rows.append(
            dict(
                benchmark="train_step",
                metric=f"share: {part}",
                value=100 * seconds / per_step,
                unit="%",
                notes=f"{seconds:.3f} s per step",
            )
        )
    return rows


def _markdown(rows: list[dict]) -> str:
    lines = ["| metric | value | unit | notes |", "|---|---|---|---|"]
    lines += [f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
