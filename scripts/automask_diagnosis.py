"""Why the auto-mask costs a static street: the README's moving-objects diagnosis figures.

    python scripts/automask_diagnosis.py --data moving_out/data/street_drive_64x208_moving3
        [--runs moving_out/runs/paper_s_loss__static_street_1000 moving_out/runs/auto_mask__static_street_1000
         --test-data moving_out/data/street_drive_64x208]

1. At the true depth and motion (`--data`, a world rendered by `synth --moving-objects`, as
   `scripts/moving_objects.py` leaves it): per loss scale, the share of static pixels and of each
   vehicle kind's pixels where the unwarped source beats the exact warp, i.e. what monodepth2's
   auto-mask (`loss.automask`) drops even with a perfect model, the share it drops with a margin
   (`loss.automask_margin`, `--margin`: the warp must beat no motion by that fraction), and the
   share that the stationary rule (`loss.automask_stationary`, `--stationary`) drops: identity
   error below that fraction of the image's median, whatever the model. Every third frame of every
   training and test scene, its previous frame as the source; images area-resized per scale and
   the intrinsics rescaled as the loss does (`vid2depth.losses.total.compute_losses`).
2. For trained runs (`--runs`, folders with the `preds.npy` that `moving_objects.py` saves, scored
   on `--test-data`'s test scene): the median of median-scaled prediction / truth per bin of true
   depth (1 = right; a compressed map is above 1 near and below 1 far), and the share of pixels
   whose raw depth is within 10 % of the network's largest (`1 / MIN_DISP`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vid2depth.config import LossConfig
from vid2depth.data.synthetic import load_sequence
from vid2depth.data.synthetic.scene import VEHICLE_KINDS
from vid2depth.demo import pipeline
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.geometry.camera import scale_intrinsics
from vid2depth.geometry.warp import inverse_warp
from vid2depth.losses.total import _moves, _pixel_error
from vid2depth.models.depth_net import MIN_DISP

DEPTH_BINS = ((0, 5), (5, 10), (10, 20), (20, 40), (40, 80))
"""Bins of true depth (m) for the depth-ratio profile."""
SKY_DEPTH = 1000.0
"""The depth the exact warp gives the sky (0 in the ground truth): far enough not to move."""


def masked_at_truth(data: Path, num_scales: int = 4, every: int = 3, margin: float = 0.1, stationary: float = 0.2
                    ) -> dict[str, dict[int, dict[str, float]]]:
    """Per rule ("automask", "margin", "stationary"), per scale, the share of static and of each
    vehicle kind's pixels (valid in the warp) that the rule drops at the true depth and motion:
    the auto-mask (a tie, which training breaks by noise, counts as kept), the auto-mask with
    `margin`, the stationary rule at `stationary`."""
    cfg = LossConfig()
    weights = {"reconstruction": cfg.reconstruction_weight, "ssim": cfg.ssim_weight}
    regions = ("static", *VEHICLE_KINDS)
    rules = {
        "automask": lambda error, identity: identity < error,
        "margin": lambda error, identity: ~(error < (1 - margin) * identity),
        "stationary": lambda error, identity: ~_moves(identity[None, None], stationary)[0, 0],
    }
    dropped = {rule: {s: {name: [] for name in regions} for s in range(num_scales)} for rule in rules}
    directories = [*synthetic_sequence_dirs(data, "train"), *synthetic_sequence_dirs(data, "test")]
    for directory in directories:
        sequence = load_sequence(directory)
        if sequence.vehicle_kind is None:
            raise SystemExit(f"{directory}: no vehicle kinds in its masks; render it with synth --moving-objects")
        K = torch.from_numpy(sequence.K)[None].float()
        for k in range(1, len(sequence.frames), every):
            images = torch.from_numpy(sequence.frames[k - 1 : k + 1]).permute(0, 3, 1, 2).float() / 255
            depth = torch.from_numpy(np.where(sequence.depths[k] > 0, sequence.depths[k], SKY_DEPTH))[None, None]
            kind = torch.from_numpy(sequence.vehicle_kind[k].astype(np.float32))[None, None]
            T_src_tgt = torch.from_numpy(np.linalg.inv(sequence.poses[k - 1]) @ sequence.poses[k])[None].float()
            height, width = images.shape[-2:]
            for s in range(num_scales):
                size = (height // 2**s, width // 2**s)
                scaled = images if s == 0 else F.interpolate(images, size=size, mode="area")
                source, target = scaled[:1], scaled[1:]
                K_s = scale_intrinsics(K, size[1] / width, size[0] / height)
                warped, valid = inverse_warp(source, F.interpolate(depth.float(), size=size, mode="nearest"),
                                             T_src_tgt, K_s)
                error = _pixel_error(warped, target, weights, True)[0][0, 0]
                identity = _pixel_error(source, target, weights, True)[0][0, 0]
                labels = F.interpolate(kind, size=size, mode="nearest")[0, 0].numpy()
                inside = valid[0, 0].numpy() > 0
                for rule, drops in rules.items():
                    drop = drops(error, identity).numpy()
                    for index, name in enumerate(regions):
                        where = inside & (labels == index - 1)  # -1 static, then the kinds in order
                        dropped[rule][s][name].append(drop[where])
    return {rule: {s: {name: float(np.concatenate(parts).mean()) if sum(p.size for p in parts) else float("nan")
                       for name, parts in by_region.items()} for s, by_region in by_scale.items()}
            for rule, by_scale in dropped.items()}


def depth_profile(run: Path, test_data: Path) -> tuple[dict[str, float], float]:
    """Median of median-scaled prediction / truth per `DEPTH_BINS` bin, and the share of pixels at
    the network's depth cap, for a run's saved test predictions."""
    preds = np.load(run / "preds.npy")
    _, gts, _ = pipeline._test_frames(test_data)
    if preds.shape != gts.shape:
        raise SystemExit(f"{run / 'preds.npy'}: shape {preds.shape}, but {test_data}'s test frames are {gts.shape}")
    ratios, truths = [], []
    for pred, gt in zip(preds, gts):
        valid = (gt > 1e-3) & (gt < pipeline.MAX_DEPTH)
        scaled = np.clip(pred * np.median(gt[valid]) / np.median(pred[valid]), 1e-3, pipeline.MAX_DEPTH)
        ratios.append(scaled[valid] / gt[valid])
        truths.append(gt[valid])
    ratio, truth = np.concatenate(ratios), np.concatenate(truths)
    profile = {f"{low}-{high} m": float(np.median(ratio[(truth >= low) & (truth < high)]))
               if ((truth >= low) & (truth < high)).any() else float("nan") for low, high in DEPTH_BINS}
    return profile, float((preds >= 0.9 / MIN_DISP).mean())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a world rendered with synth --moving-objects")
    parser.add_argument("--runs", type=Path, nargs="*", default=[], help="run folders with preds.npy (default: none)")
    parser.add_argument("--test-data", type=Path, help="the world the runs were scored on (default: --data)")
    parser.add_argument("--margin", type=float, default=0.1,
                        help="the auto-mask's margin, a fraction of the identity error (default: 0.1)")
    parser.add_argument("--stationary", type=float, default=0.2,
                        help="the stationary rule's fraction of the median identity error (default: 0.2)")
    args = parser.parse_args(argv)
    shares = masked_at_truth(args.data, margin=args.margin, stationary=args.stationary)
    result = {"masked_at_truth": shares["automask"], "margin_at_truth": shares["margin"],
              "stationary_at_truth": shares["stationary"], "runs": {}}
    titles = {"automask": "auto-mask", "margin": f"auto-mask with margin {args.margin:g}",
              "stationary": f"stationary rule at {args.stationary:g}"}
    for rule, table in shares.items():
        print(f"\nDropped at the true depth and motion by the {titles[rule]}:")
        print("| scale | " + " | ".join(table[0]) + " |")
        print("|---" * (1 + len(table[0])) + "|")
        for s, row in table.items():
            print(f"| {s} | " + " | ".join(f"{100 * v:.0f} %" for v in row.values()) + " |")
    for run in args.runs:
        profile, capped = depth_profile(run, args.test_data or args.data)
        result["runs"][str(run)] = {"ratio_by_depth": profile, "at_depth_cap": capped}
        cells = ", ".join(f"{name}: {value:.2f}" for name, value in profile.items())
        print(f"{run.name}: {cells}; at the depth cap {100 * capped:.1f} %")
    return result


if __name__ == "__main__":
    main()
