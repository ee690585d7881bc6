"""Why a learned focal length drifts: the loss's pull on the focal length, by term and by motion part.

    python scripts/focal_diagnosis.py --data runs/learned_intrinsics/data/park_handheld_64x208
        [--checkpoint runs/learned_intrinsics/runs/true_600/checkpoints/last.pt ...] [--at 1.0]
        [--scales 0.6,0.8,0.9,1,1.1,1.2,1.4] [--snippets 40]

Snippets: every sixth (`--every`) 3-frame snippet of the first four training scenes of `--data` (a world that
`benchmarks/learned_intrinsics.py` or `vid2depth synth` rendered, whose depth, motions and K are
exact), in batches of 8.

1. At the truth (the exact depth, the sky at `SKY_DEPTH`, and the exact motions): each loss term
   summed over the snippets with fx and fy multiplied by each of `--scales` (1 = the true K), the
   loss config the default. The photometric terms are lowest at the truth.
2. Per `--checkpoint`: its networks' depth and motions on the same snippets (train mode, as in a
   training step) held fixed, the derivative of the loss with respect to `log f` (fx and fy both
   multiplied by `exp(s)`, at `s = 0`) at K = the data's K times `--at`, with the checkpoint's
   loss config: of the photometric terms (reconstruction and SSIM at their weights) with the
   motions as predicted, with their rotations only, their translations only, and without the
   sideways translation (tx, ty); and of the 3D loss at its weight (through the backprojection
   of P, the only way its approximate gradient can reach K); and of the photometric terms with
   fx alone and fy alone scaled. Positive: a descent step shortens the focal length. With
   `model.focal_relative_motion` in the checkpoint the network's output is read as training
   reads it (`vid2depth.models.pose_net.focal_relative`), at the K the derivative is taken at,
   and its sideways parts scale with `1 / f`, so the derivative is the one training follows.
   (Before 2026-12-21 the output was read as metric motions, i.e. at the start focal length
   `f0`, which overstated the turns and sideways steps by `f / f0` at a checkpoint whose camera
   had moved.) Also the network's rotation gain per axis: the least-squares slope of its
   angles on the true ones (1 = it measures the whole rotation).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vid2depth.config import LossConfig
from vid2depth.data.synthetic import load_sequence
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.geometry.pose import mat_to_pose_vec
from vid2depth.losses.total import compute_losses
from vid2depth.models.pose_net import focal_relative, start_focal
from vid2depth.training.checkpoint import load_models

SKY_DEPTH = 1000.0
"""The depth given to the sky (0 in the ground truth) at the truth: far enough not to move."""
SCENES, EVERY, BATCH = 4, 6, 8
PARTS = {
    "as predicted": None,
    "rotations only": slice(0, 3),  # the translations zeroed
    "translations only": slice(3, 6),  # the rotations zeroed
    "no sideways translation": slice(0, 2),  # tx, ty zeroed
}


def snippets(data: Path, every: int = EVERY) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]:
    """`(images (3, 3, H, W), depth (3, 1, H, W), motion (2, 6), K (3, 3))` per snippet."""
    out = []
    for directory in synthetic_sequence_dirs(data, "train")[:SCENES]:
        sequence = load_sequence(directory)
        for k in range(1, len(sequence.frames) - 1, every):
            images = torch.from_numpy(np.stack(sequence.frames[k - 1 : k + 2])).permute(0, 3, 1, 2).float() / 255
            depth = np.stack([np.where(d > 0, d, SKY_DEPTH) for d in sequence.depths[k - 1 : k + 2]])
            motion = torch.cat([
                mat_to_pose_vec(torch.from_numpy(np.linalg.inv(sequence.poses[j]) @ sequence.poses[j + 1])[None].float())
                for j in (k - 1, k)
            ])
            out.append((images, torch.from_numpy(depth)[:, None].float(), motion, torch.from_numpy(sequence.K).float()))
    if len(out) < 2:
        raise SystemExit(f"{data}: {len(out)} snippet(s); the networks' batch norm needs 2 (use a smaller --every)")
    return out


def batches(items: list) -> Iterator[tuple[torch.Tensor, ...]]:
    """Batches of `BATCH` snippets, a last one of a single snippet joined to the one before (batch
    norm in train mode needs two examples)."""
    starts = list(range(0, len(items), BATCH))
    if len(starts) > 1 and len(items) - starts[-1] == 1:
        starts.pop()
    for start, end in zip(starts, [*starts[1:], len(items)]):
        yield tuple(torch.stack(parts) for parts in zip(*items[start:end]))


def scaled_focal(K: torch.Tensor, factor: torch.Tensor | float, axes: tuple[int, ...] = (0, 1)) -> torch.Tensor:
    """`K` `(B, 3, 3)` with fx (axis 0) and fy (axis 1) times `factor` (differentiably)."""
    focal = torch.as_tensor(factor, dtype=K.dtype)
    diagonal = torch.zeros(3, 3, dtype=K.dtype)
    for axis in axes:
        diagonal[axis, axis] = 1.0
    return K * (1 + diagonal * (focal - 1))


def at_truth(items: list, scales: Sequence[float]) -> dict[str, dict[str, float]]:
    cfg = LossConfig()
    table = {}
    for factor in scales:
        sums: dict[str, float] = {}
        for images, depth, motion, K in batches(items):
            disp = 1.0 / depth
            disps = [[disp[:, i] if s == 0 else F.interpolate(disp[:, i], scale_factor=0.5**s, mode="area")
                      for s in range(cfg.num_scales)] for i in range(images.shape[1])]
            with torch.no_grad():
                _, terms, _ = compute_losses(list(images.unbind(1)), disps, motion, scaled_focal(K, factor), cfg)
            for name in ("reconstruction", "ssim", "icp", "total"):
                sums[name] = sums.get(name, 0.0) + float(terms[name])
        table[f"{factor:g}"] = sums
    return table


def focal_pull(items: list, checkpoint: Path, at: float) -> dict[str, float]:
    depth_net, pose_net, config = load_models(checkpoint, "cpu")
    depth_net.train()
    pose_net.train()
    relative = config.model.motion_is_focal_relative
    photometric = dataclasses.replace(config.loss, smoothness_weight=0.0, icp_weight=0.0)
    three_d = dataclasses.replace(config.loss, reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0)
    outputs, truth = [], []
    with torch.no_grad():
        for images, _, true_motion, K in batches(items):
            truth.append(true_motion)
            b, n, _, h, w = images.shape
            flat = depth_net(images.reshape(b * n, 3, h, w))
            disps = [[d.float().reshape(b, n, 1, *d.shape[-2:])[:, i] for d in flat] for i in range(n)]
            motion = pose_net(images.reshape(b, n * 3, h, w)).float()
            if relative:
                # The network's output stands for image motion: read it at the focal length the
                # derivative is taken at, as training reads it at the learned one.
                motion = focal_relative(motion, scaled_focal(K, at), start_focal(w))
            outputs.append((images, disps, motion, K))
    cases = {f"photometric, {part}": (photometric, cut, (0, 1)) for part, cut in PARTS.items()}
    cases["photometric, fx alone"] = (photometric, None, (0,))
    cases["photometric, fy alone"] = (photometric, None, (1,))
    if config.loss.use_icp:
        cases["3D loss"] = (three_d, None, (0, 1))
    pulls = {}
    for name, (cfg, cut, axes) in cases.items():
        total = 0.0
        for images, disps, predicted, K in outputs:
            log_scale = torch.zeros((), requires_grad=True)
            factor = torch.exp(log_scale)
            motion = predicted.clone()
            if cut is not None:
                motion[..., cut] = 0.0
            icp_motion = None
            if relative:
                # tx, ry times f0 / fx and ty, rx times f0 / fy: at fixed network output they scale
                # with 1 / f; the 3D loss gets them without that gradient, as in training.
                x = 1.0 / factor if 0 in axes else torch.ones(())
                y = 1.0 / factor if 1 in axes else torch.ones(())
                one = torch.ones(())
                icp_motion = motion.clone()
                motion = motion * torch.stack([x, y, one, y, x, one])
            loss, _, _ = compute_losses(list(images.unbind(1)), disps, motion, scaled_focal(scaled_focal(K, at), factor, axes), cfg,
                                        icp_motion)
            if loss.requires_grad:
                loss.backward()
                total += float(log_scale.grad)
        pulls[name] = total
    # How much of the true rotation the network measures: the least-squares slope of its (metric)
    # angles on the true ones, per axis (translations are only known up to the depth's scale).
    predicted, true = torch.cat([o[2] for o in outputs]), torch.cat(truth)
    for axis, name in ((3, "rx"), (4, "ry"), (5, "rz")):
        p, t = predicted[..., axis].flatten(), true[..., axis].flatten()
        pulls[f"rotation gain {name}"] = float((p * t).sum() / (t * t).sum())
    return pulls


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a synthetic world's prepared folder")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[], help="repeatable")
    parser.add_argument("--at", type=float, default=1.0, help="the checkpoints' K = the data's times this (default 1)")
    parser.add_argument("--every", type=int, default=EVERY, help=f"a snippet every this many frames (default {EVERY})")
    parser.add_argument("--scales", default="0.6,0.8,0.9,1,1.1,1.2,1.4", help="focal factors at the truth")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    items = snippets(args.data, args.every)
    results = {"snippets": len(items), "truth": at_truth(items, [float(x) for x in args.scales.split(",")]),
               "checkpoints": {}}
    print(f"{len(items)} snippets of {args.data}")
    print("At the truth, the loss terms summed over the snippets, fx and fy times:")
    print("| factor | reconstruction | SSIM | 3D loss | total |\n|---|---|---|---|---|")
    for factor, sums in results["truth"].items():
        print(f"| {factor} | {sums['reconstruction']:.4f} | {sums['ssim']:.4f} | {sums['icp']:.4f} | {sums['total']:.4f} |")
    for checkpoint in args.checkpoint:
        pulls = focal_pull(items, checkpoint, args.at)
        results["checkpoints"][str(checkpoint)] = {"at": args.at, **pulls}
        print(f"\n{checkpoint}, K = data's x {args.at:g}: d loss / d log f (positive: descent shortens f)")
        for name, value in pulls.items():
            print(f"  {name:45s} {value:.2f}" if name.startswith("rotation gain") else f"  {name:45s} {value:+.4f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
