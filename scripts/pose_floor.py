"""How well do the frames themselves determine the demo's ego-motion? A floor for the ATE target.

    python scripts/pose_floor.py --data DATA_ROOT [--checkpoint CKPT] [--iterations 10] [--json OUT]

DATA_ROOT is a synthetic world's prepared folder (the demo's street data, e.g.
demo_out/data/street_drive_64x208): its test scene has exact depth and poses. Each 3-frame
snippet's two motions (frame 0 and frame 2 seen from the middle frame, as the training warp sees
them) are estimated by direct photometric alignment, the classical method the networks stand in
for (`vid2depth.geometry.align`: Gauss-Newton on the 6-vector that minimises the Huber of the
warp's residual in the principled mask, coarse to fine), `--iterations` steps per level. Each
result is scored by the demo's ATE (SfMLearner, 3-frame snippets, scale aligned per snippet) on
the test scene, beside the demo's mean-training-motion baseline:

- exact depth, started at the exact motions: how far the photometric optimum at this resolution
  lies from the truth (rendering, occlusions, the 64x208 sampling), i.e. about the best any
  method that reads the motion from the images of one snippet can do;
- with `--checkpoint` also: its pose network as it is; that motion refined with the exact depth;
  and refined with the checkpoint's own depth (what test-time refinement would buy).

Each row also gives the mean rotation error (the angle of `R_pred^T R_true`) and the angle
between the predicted and the true translation, per frame pair (`vid2depth.eval.pose`'s, as
`scripts/handheld.py` reports them).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vid2depth.data.synthetic import load_sequence
from vid2depth.demo.pipeline import mean_motion_snippets
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.eval.infer import images_to_tensor, predict_snippet_motions, snippet_poses
from vid2depth.eval.pose import (
    ate_over_snippets, invert_rigid, rotation_angle_deg, snippet_starts, translation_angle_deg,
)
from vid2depth.geometry.align import align
from vid2depth.geometry.pose import invert_pose, mat_to_pose_vec, pose_vec_to_mat
from vid2depth.models.depth_net import disp_to_depth
from vid2depth.training.checkpoint import load_models

SKY_DEPTH = 1000.0
"""The depth given to the sky (0 in the ground truth): far enough not to move."""
BATCH = 16
BASELINE = "mean training motion (the demo's baseline)"


def refine_snippets(motions: np.ndarray, images: torch.Tensor, depths: torch.Tensor, starts: Sequence[int],
                    K: torch.Tensor, iterations: int) -> np.ndarray:
    """`motions` (S, 2, 4, 4), `T_k_{k+1}` per snippet, refined by `align` with the middle frame's depth."""
    refined = motions.copy()
    for begin in range(0, len(starts), BATCH):
        middle = torch.tensor([s + 1 for s in starts[begin : begin + BATCH]])
        chunk = slice(begin, begin + len(middle))
        T_0_1 = torch.from_numpy(motions[chunk, 0]).float()
        T_2_1 = invert_pose(torch.from_numpy(motions[chunk, 1]).float())
        Ks = K[None].expand(len(middle), 3, 3)
        v01 = align(images[middle - 1], images[middle], depths[middle], mat_to_pose_vec(T_0_1), Ks, iterations)
        v21 = align(images[middle + 1], images[middle], depths[middle], mat_to_pose_vec(T_2_1), Ks, iterations)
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
    depths = np.asarray(sequence.depths)
    exact_depth = torch.from_numpy(np.where(depths > 0, depths, SKY_DEPTH)).float()[:, None]
    exact = np.stack([[invert_rigid(poses[s]) @ poses[s + 1], invert_rigid(poses[s + 1]) @ poses[s + 2]]
                      for s in starts])

    def score(motions: np.ndarray) -> dict[str, float]:
        """ATE, and the mean rotation error and translation-direction error per frame pair (degrees)."""
        return {"ate": ate_over_snippets(poses, snippet_poses(motions))["ate_sfmlearner"]["mean"],
                "rotation_error_deg": float(rotation_angle_deg(
                    np.swapaxes(motions[..., :3, :3], -1, -2) @ exact[..., :3, :3]).mean()),
                "translation_angle_deg": float(translation_angle_deg(motions[..., :3, 3], exact[..., :3, 3]).mean())}

    mean_poses = mean_motion_snippets(args.data, len(poses), 3)  # (S, 3, 4, 4)
    mean_motions = np.einsum("skij,skjl->skil", np.linalg.inv(mean_poses[:, :-1]), mean_poses[:, 1:])
    rows = {BASELINE: score(mean_motions)}
    with torch.no_grad():
        rows["exact depth, aligned from the exact motions"] = score(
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
            rows["pose network"] = score(predicted)
            rows["pose network, aligned with the exact depth"] = score(
                refine_snippets(predicted, images, exact_depth, starts, K, args.iterations))
            rows["pose network, aligned with its own depth"] = score(
                refine_snippets(predicted, images, learned_depth, starts, K, args.iterations))
    baseline = rows[BASELINE]["ate"]
    true_turn = float(rotation_angle_deg(exact[..., :3, :3]).mean())
    print(f"{len(starts)} snippets of {args.data} (test scene); true rotation {true_turn:.2f}° a frame pair")
    print("| motion | ATE (SfMLearner) | × baseline | rotation error ° | translation angle ° |\n|---|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row['ate']:.4f} | {row['ate'] / baseline:.2f} | {row['rotation_error_deg']:.2f} | "
              f"{row['translation_angle_deg']:.1f} |")
    results = {"snippets": len(starts), "true_rotation_deg": true_turn, "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
