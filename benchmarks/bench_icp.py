"""ICP and the 3D loss: milliseconds per cloud pair, and the loss's share of a training step.

The clouds are a street-like box (road 1.65 m below the camera, house fronts 6 m to either side,
a wall 60 m ahead) rendered analytically at 128x416 (`--height`, `--width`) with KITTI-like intrinsics from two cameras
0.9 m apart with a small turn; P is moved by the true ego-motion plus a small error, so ICP has
a real correction to find. ICP runs a fixed 10 iterations (tolerance 0: no early stop), normals
of both clouds included, on torch's CPU threads (2 by default, as the target asks).

How: wall-clock time of whole `icp` / `icp_loss` calls, the minimum over repeats (the machine is
shared, so the minimum is the least disturbed run); process CPU time is given alongside.

Rows:
- `icp` per pair, point-to-plane + projective (the default), batch 4 (per pair = call / 4) and
  batch 1, with every point in the solve and with the loss's subsampled solve;
- point-to-point + projective, and the release's point-to-point + nearest neighbour (kd-tree);
- the 3D loss of one training step: 4 scales x 4 ordered pairs (3 frames) x batch 4, forward and
  backward;
- the share of a full training step (DepthNet + PoseNet + all losses + backward + Adam) that the
  3D loss adds, from steps with `icp_weight` 0 and 0.1 alternated.

    .venv/bin/python benchmarks/bench_icp.py [--threads 2] [--repeats 15] [--model-width 1.0] [--skip-step]
        [--height 128 --width 416]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Sequence

import torch

import vid2depth.losses.total as total
from vid2depth.config import LossConfig, ModelConfig
from vid2depth.geometry.camera import backproject, invert_intrinsics, scale_intrinsics, transform_points
from vid2depth.geometry.icp import icp
from vid2depth.geometry.pose import euler_to_rotation, mat_to_pose_vec, pose_vec_to_mat
from vid2depth.losses.icp import SOLVE_POINTS, icp_loss
from vid2depth.models import build_models

HEIGHT, WIDTH = 128, 416
# (outward normal, offset): the inside of the box is n . x < offset (x right, y down, z forward).
_STREET = [((0.0, 1.0, 0.0), 1.65), ((0.0, -1.0, 0.0), 12.0), ((1.0, 0.0, 0.0), 6.0), ((-1.0, 0.0, 0.0), 6.0),
           ((0.0, 0.0, 1.0), 60.0), ((0.0, 0.0, -1.0), 5.0), ((0.5, 0.0, 0.866), 30.0)]


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--repeats", type=int, default=15, help="timed calls per figure (the minimum is kept)")
    parser.add_argument("--model-width", type=float, default=1.0, help="network width for the step share")
    parser.add_argument("--skip-step", action="store_true", help="skip the full training-step comparison")
    parser.add_argument("--height", type=int, default=HEIGHT, help=f"frame height (default {HEIGHT})")
    parser.add_argument("--width", type=int, default=WIDTH, help=f"frame width (default {WIDTH})")
    return parser.parse_args(list(argv))


def _K(batch: int, H: int, W: int) -> torch.Tensor:
    # KITTI's intrinsics relative to the image size, as bench_train_step.
    K = torch.tensor([[0.58 * W, 0, (W - 1) / 2], [0, 1.92 * H, (H - 1) / 2], [0, 0, 1.0]])
    return K.expand(batch, 3, 3).contiguous()


def _pose(vec: Sequence[float]) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = euler_to_rotation(torch.tensor([vec[3:]], dtype=torch.float64))[0]
    T[:3, 3] = torch.tensor(vec[:3], dtype=torch.float64)
    return T


def _render(T_world_cam: torch.Tensor, K: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Depth `(1, 1, H, W)` of the street box seen from `T_world_cam`."""
    rays = backproject(torch.ones(1, 1, H, W, dtype=torch.float64), invert_intrinsics(K[:1].double()))[0]
    directions = rays @ T_world_cam[:3, :3].T
    depth = torch.full((H, W), math.inf, dtype=torch.float64)
    for normal, offset in _STREET:
        n = torch.tensor(normal, dtype=torch.float64)
        n = n / n.norm()
        along = directions @ n
        hit = (offset - n @ T_world_cam[:3, 3]) / along
        depth = torch.where((along > 1e-9) & (hit > 0), torch.minimum(depth, hit), depth)
    return depth[None, None].float()


def _clouds(batch: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """P (frame j), Q (frame i), depth_j, the perturbed ego-motion vector of T_i_j, and K."""
    K = _K(batch, H, W)
    T_world_i = _pose([0.0, 0.0, 0.0, 0.01, 0.05, 0.0])
    T_i_j = _pose([0.02, 0.01, 0.9, 0.002, -0.01, 0.001])
    depth_i = _render(T_world_i, K, H, W).expand(batch, 1, H, W).contiguous()
    depth_j = _render(T_world_i @ T_i_j, K, H, W).expand(batch, 1, H, W).contiguous()
    Q = backproject(depth_i, invert_intrinsics(K))
    P = backproject(depth_j, invert_intrinsics(K))
    error = torch.tensor([[0.03, -0.02, 0.05, 0.004, -0.006, 0.003]])
    egomotion = (mat_to_pose_vec(T_i_j[None]).float() + error).expand(batch, 6).contiguous()
    return P, Q, depth_j, egomotion, K


def _time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Minimum wall and process-CPU seconds of `fn` over `repeats` calls, after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def _icp_rows(repeats: int, H: int, W: int) -> list[dict]:
    rows = []
    stride = max(1, math.isqrt(H * W // SOLVE_POINTS))  # as `icp` subsamples P for its solve
    solved = len(range(0, H, stride)) * len(range(0, W, stride))
    cases = [
        ("point_to_plane", "projective", SOLVE_POINTS, 4,
         f"the 3D loss's setting (solve on {solved / 1000:.0f}k of {H * W / 1000:.0f}k points)"),
        ("point_to_plane", "projective", None, 4, "every point in the solve"),
        ("point_to_plane", "projective", SOLVE_POINTS, 1, "batch 1"),
        ("point_to_plane", "projective", None, 1, "batch 1, every point in the solve"),
        ("point_to_point", "projective", None, 4, "every point in the solve"),
        ("point_to_point", "nearest", None, 1, "the release's ICP: scipy kd-tree, batch 1"),
    ]
    for metric, correspondence, solve_points, batch, note in cases:
        P, Q, _, egomotion, K = _clouds(batch, H, W)
        P_moved = transform_points(pose_vec_to_mat(egomotion), P)
        result = icp(P_moved, Q, K, metric, correspondence, 10, tolerance=0, min_solve_points=solve_points)

        def call() -> None:
            icp(P_moved, Q, K, metric, correspondence, 10, tolerance=0, min_solve_points=solve_points)

        wall, cpu = _time(call, repeats if correspondence == "projective" else 1)
        rows.append(
            dict(
                benchmark="icp",
                metric=f"ms per pair, {metric}, {correspondence}",
                value=1e3 * wall / batch,
                unit="ms",
                notes=(
                    f"{H}x{W}, 10 iterations, batch {batch}, "
                    f"{'normals of both clouds included' if metric == 'point_to_plane' else 'no normals'}; {note}; "
                    f"CPU time {1e3 * cpu / batch:.1f} ms; |T'| = {result.transform_vec.abs().mean():.4f}"
                ),
            )
        )
    return rows


def _loss_inputs(batch: int, H: int, W: int) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """(depth_j leaf, egomotion leaf, Q, K) for the 4 scales x 4 ordered pairs of a 3-frame step."""
    P, Q, depth_j, egomotion, K = _clouds(batch, H, W)
    inputs = []
    for s in range(4):
        size = (H // 2**s, W // 2**s)
        K_s = scale_intrinsics(K, 0.5**s, 0.5**s)
        depth_s = torch.nn.functional.interpolate(depth_j, size=size, mode="area")
        Q_s = backproject(torch.nn.functional.interpolate(Q[..., 2][:, None], size=size, mode="area"),
                          invert_intrinsics(K_s))
        for _ in range(4):
            inputs.append((depth_s.clone().requires_grad_(True), egomotion.clone().requires_grad_(True), Q_s, K_s))
    return inputs


def _loss_rows(repeats: int, H: int, W: int) -> list[dict]:
    batch = 4
    inputs = _loss_inputs(batch, H, W)

    def icp_step() -> None:
        total_loss = 0.0
        for index, (depth, egomotion, Q_s, K_s) in enumerate(inputs):
            P_s = backproject(depth, invert_intrinsics(K_s))
            transform_loss, residual_loss = icp_loss(P_s, egomotion, Q_s, K_s)
            total_loss = total_loss + (transform_loss + residual_loss) / 2 ** (index // 4)
        total_loss.backward()

    wall, cpu = _time(icp_step, repeats)
    return [
        dict(
            benchmark="icp_loss",
            metric="3D loss per training step",
            value=1e3 * wall,
            unit="ms",
            notes=(
                f"4 scales x 4 ordered pairs x batch 4 = 64 cloud pairs (16 at {H}x{W}), forward + "
                f"backward, point-to-plane, projective, 10 iterations; CPU time {1e3 * cpu:.0f} ms"
            ),
        )
    ]


def _step_rows(repeats: int, model_width: float, H: int, W: int) -> list[dict]:
    """Full training steps with the 3D loss off and on, alternated so both see the same load."""
    torch.manual_seed(0)
    depth_net, pose_net = (m.train() for m in build_models(ModelConfig(3, model_width)))
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=2e-4)
    B, N = 4, 3
    images = [torch.rand(B, 3, H, W) for _ in range(N)]
    K = _K(B, H, W)
    configs = {"off": LossConfig(icp_weight=0.0), "on": LossConfig(icp_weight=0.1)}

    def step(cfg: LossConfig) -> None:
        stacked = depth_net(torch.cat(images))
        disps = [list(frame) for frame in zip(*(d.chunk(N) for d in stacked))]
        egomotion = pose_net(torch.cat(images, dim=1))
        loss, _, _ = total.compute_losses(images, disps, egomotion, K, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    wall: dict[str, list[float]] = {"off": [], "on": []}
    cpu: dict[str, list[float]] = {"off": [], "on": []}
    for name in configs:
        step(configs[name])  # warm-up
    for _ in range(repeats):
        for name, cfg in configs.items():
            w0, c0 = time.perf_counter(), time.process_time()
            step(cfg)
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    off, on = min(wall["off"]), min(wall["on"])
    cpu_off, cpu_on = min(cpu["off"]), min(cpu["on"])
    setting = f"{H}x{W}, batch 4, 3 frames, width {model_width:g}, min of {repeats} alternated steps"
    return [
        dict(benchmark="icp_step", metric="step without 3D loss", value=off, unit="s",
             notes=f"{setting}; CPU time {cpu_off:.2f} s"),
        dict(benchmark="icp_step", metric="step with 3D loss", value=on, unit="s",
             notes=f"{setting}; CPU time {cpu_on:.2f} s"),
        dict(benchmark="icp_step", metric="3D loss share of the step", value=100 * (on - off) / on, unit="%",
             notes=f"(with - without) / with, wall clock; from CPU time: {100 * (cpu_on - cpu_off) / cpu_on:.1f} %"),
    ]


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    args = _parse(argv or [])
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    size = (args.height, args.width)
    rows = _icp_rows(args.repeats, *size) + _loss_rows(max(3, args.repeats // 3), *size)
    if not args.skip_step:
        rows += _step_rows(max(2, args.repeats // 5), args.model_width, *size)
    for row in rows:
        row["notes"] += f"; {torch.get_num_threads()} threads, load average {load:.1f} at start"
    return rows


def _markdown(rows: list[dict]) -> str:
    lines = ["| benchmark | metric | value | unit | notes |", "|---|---|---|---|---|"]
    lines += [f"| {r['benchmark']} | {r['metric']} | {r['value']:.3g} | {r['unit']} | {r['notes']} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    print(_markdown(main(sys.argv[1:])))
