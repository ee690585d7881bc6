"""How well do the frames themselves determine the demo's ego-motion? A floor for the ATE target.

    python scripts/pose_floor.py --data DATA_ROOT [--checkpoint CKPT] [--iterations 10] [--json OUT]

DATA_ROOT is a synthetic world's prepared folder (the demo's street data, e.g.
demo_out/data/street_drive_64x208): its test scene has exact depth and poses. Each 3-frame
snippet's two motions (frame 0 and frame 2 seen from the middle frame, as the training warp sees
them) are estimated by direct photometric alignment, the classical method the networks stand in
for: Gauss-Newton on the 6-vector of `T_src_tgt` (`vid2depth.geometry.pose` convention) that
minimises the Huber (`HUBER` in intensity) of `inverse_warp(source, depth of the middle frame) -
middle frame` inside the principled mask, coarse to fine over `LEVELS` (pooled, box-blurred
copies of the frames), `--iterations` steps per level, with a central-difference Jacobian and a
little Levenberg damping. Each result is scored by the demo's ATE (SfMLearner, 3-frame snippets,
scale aligned per snippet) on the test scene, beside the demo's mean-training-motion baseline:

- exact depth, started at the exact motions: how far the photometric optimum at this resolution
  lies from the truth (rendering, occlusions, the 64x208 sampling), i.e. about the best any
  method that reads the motion from the images of one snippet can do;
- with `--checkpoint` also: its pose network as it is; that motion refined with the exact depth;
  and refined with the checkpoint's own depth (what test-time refinement would buy).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vid2depth.data.synthetic import load_sequence
from vid2depth.demo.pipeline import mean_motion_snippets
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.eval.infer import images_to_tensor, predict_snippet_motions, snippet_poses
from vid2depth.eval.pose import ate_over_snippets, invert_rigid, snippet_starts
from vid2depth.geometry.camera import scale_intrinsics
from vid2depth.geometry.pose import invert_pose, mat_to_pose_vec, pose_vec_to_mat
from vid2depth.geometry.warp import inverse_warp
from vid2depth.models.depth_net import disp_to_depth
from vid2depth.training.checkpoint import load_models

SKY_DEPTH = 1000.0
"""The depth given to the sky (0 in the ground truth): far enough not to move."""
LEVELS = ((4, 3), (2, 1), (1, 1))
"""(pool, blur) per level, coarse to fine: the frames averaged over pool x pool pixels, then over a
blur x blur box."""
HUBER = 0.05
"""Residuals (intensity in [0, 1]) above this count linearly."""
STEPS = (1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)
"""Central-difference steps of (tx, ty, tz) in the depth's units and (rx, ry, rz) in radians."""
DAMPING = 1e-3
BATCH = 16


def _level(image: torch.Tensor, pool: int, blur: int) -> torch.Tensor:
    if pool > 1:
        image = F.avg_pool2d(image, pool)
    if blur > 1:
        image = F.avg_pool2d(F.pad(image, (blur // 2,) * 4, mode="replicate"), blur, stride=1)
    return image


def align(source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, vec: torch.Tensor, K: torch.Tensor,
          iterations: int) -> torch.Tensor:
    """The motion `T_src_tgt` (B, 6) that best warps `source` onto `target` (B, 3, H, W) through
    `depth` (B, 1, H, W) of the target, started at `vec`; K (3, 3) of the H x W frames."""
    height, width = target.shape[-2:]
    vec = vec.clone()
    for pool, blur in LEVELS:
        src, tgt = _level(source, pool, blur), _level(target, pool, blur)
        dep = F.avg_pool2d(depth, pool) if pool > 1 else depth
        K_level = scale_intrinsics(K[None].expand(len(vec), 3, 3), src.shape[-2] / height, src.shape[-1] / width)

        def residual(v: torch.Tensor) -> torch.Tensor:
            warped, mask = inverse_warp(src, dep, pose_vec_to_mat(v), K_level)
            return ((warped - tgt) * mask).flatten(1)  # (B, 3 h w)

        for _ in range(iterations):
            r = residual(vec)
            columns = []
            for axis, step in enumerate(STEPS):
                delta = torch.zeros(6, dtype=vec.dtype)
                delta[axis] = step
                columns.append((residual(vec + delta) - residual(vec - delta)) / (2 * step))
            J = torch.stack(columns, dim=-1)  # (B, 3 h w, 6)
            weight = (HUBER / r.abs().clamp_min(HUBER)).clamp(max=1.0)  # IRLS weights of the Huber
            JtJ = torch.einsum("bni,bn,bnj->bij", J, weight, J)
            JtJ = JtJ + DAMPING * torch.diag_embed(torch.diagonal(JtJ, dim1=1, dim2=2)) + 1e-12 * torch.eye(6)
            vec = vec + torch.linalg.solve(JtJ, -torch.einsum("bni,bn,bn->bi", J, weight, r))
    return vec


def refine_snippets(motions: np.ndarray, images: torch.Tensor, depths: torch.Tensor, starts: Sequence[int],
                    K: torch.Tensor, iterations: int) -> np.ndarray:
    """`motions` (S, 2, 4, 4), `T_k_{k+1}` per snippet, refined by `align` with the middle frame's depth."""
    refined = motions.copy()
    for begin in range(0, len(starts), BATCH):
        middle = torch.tensor([s + 1 for s in starts[begin : begin + BATCH]])
        chunk = slice(begin, begin + len(middle))
        T_0_1 = torch.from_numpy(motions[chunk, 0]).float()
        T_2_1 = invert_pose(torch.from_numpy(motions[chunk, 1]).float())
        v01 = align(images[middle - 1], images[middle], depths[middle], mat_to_pose_vec(T_0_1), K, iterations)
        v21 = align(images[middle + 1], images[middle], depths[middle], mat_to_pose_vec(T_2_1), K, iterations)
        refined[chunk, 0] = pose_vec_to_mat(v01).double().numpy()
        refined[chunk, 1] = invert_pose(pose_vec_to_mat(v21)).double().numpy()
    return refined


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a synthetic world's prepared folder")
    parser.add_argument("--checkpoint", type=Path, help="also score this checkpoint's networks")
    parser.add_argument("--iterations", type=int, default=10, help="Gauss-Newton steps per level (default 10)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    sequence = load_sequence(synthetic_sequence_dirs(args.data, "test")[0])
    frames, poses = sequence.frames, sequence.poses
    height, width = frames.shape[1:3]
    starts = list(snippet_starts(len(frames), 3))
    K = torch.from_numpy(sequence.K).float()
    images = images_to_tensor(frames, height, width)
    exact_depth = torch.from_numpy(np.where(np.asarray(sequence.depths) > 0, np.asarray(sequence.depths), SKY_DEPTH)).float()[:, None]
    exact = np.stack([[invert_rigid(poses[s]) @ poses[s + 1], invert_rigid(poses[s + 1]) @ poses[s + 2]]
                      for s in starts])

    def ate(motions: np.ndarray) -> float:
        return ate_over_snippets(poses, snippet_poses(motions))["ate_sfmlearner"]["mean"]

    rows = {"mean training motion (the demo's baseline)":
            ate_over_snippets(poses, mean_motion_snippets(args.data, len(poses), 3))["ate_sfmlearner"]["mean"]}
    with torch.no_grad():
        rows["exact depth, aligned from the exact motions"] = ate(
            refine_snippets(exact, images, exact_depth, starts, K, args.iterations))
        if args.checkpoint:
            depth_net, pose_net, config = load_models(args.checkpoint, "cpu")
            if (config.data.height, config.data.width) != (height, width):
                raise SystemExit(f"{args.checkpoint}: trained at {config.data.height}x{config.data.width}, "
                                 f"the data is {height}x{width}")
            depth_net.eval()
            predicted = predict_snippet_motions(pose_net, frames, starts, 3, height, width, "cpu")
            learned_depth = torch.cat([disp_to_depth(depth_net(images[i : i + BATCH])[0].float())
                                       for i in range(0, len(images), BATCH)])
            rows["pose network"] = ate(predicted)
            rows["pose network, aligned with the exact depth"] = ate(
                refine_snippets(predicted, images, exact_depth, starts, K, args.iterations))
            rows["pose network, aligned with its own depth"] = ate(
                refine_snippets(predicted, images, learned_depth, starts, K, args.iterations))
    baseline = rows["mean training motion (the demo's baseline)"]
    print(f"{len(starts)} snippets of {args.data} (test scene)")
    print("| motion | ATE (SfMLearner) | × baseline |\n|---|---|---|")
    for name, value in rows.items():
        print(f"| {name} | {value:.4f} | {value / baseline:.2f} |")
    results = {"snippets": len(starts), "ate": rows}
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
