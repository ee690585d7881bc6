"""The training gradient on a learned camera's focal length, by loss term, at a checkpoint.

    python scripts/camera_gradient.py --checkpoint RUN/checkpoints/last.pt [--batches 30]
        [--set loss.refine_motion=3 ...] [--json OUT.json]

Where `scripts/focal_diagnosis.py` holds a checkpoint's motions fixed and scales the focal length
by hand, this measures what a training step does to the learned camera: it draws `--batches`
batches of the checkpoint's own training split (augmented as in training; a fixed random choice),
runs the networks and the loss exactly as a training step does (`forward_losses`, train mode, the
batch-norm statistics put back after each pass, float32), and takes the derivative of the loss
with respect to `log f` of the global camera (`model.intrinsics_head=global`, the default of
`--learn-intrinsics`; f is fx, which with `model.square_pixels`, the default, is fy too). Per batch, of the whole loss and with each weighted term taken out (the 3D
loss, the smoothness, the refinement distance of `loss.refine_motion`), and with the refinement
off; reported as mean, standard deviation and standard error over the batches, and each term's
share (the whole minus the loss without it). Positive: a descent step shortens the focal length.
Adam moves the camera by about the ratio of the mean to the spread, whatever their size, so a
term that only adds noise slows it and a small consistent bias drives it.

`--set` changes the checkpoint's config for the measurement (e.g. `loss.refine_motion=3` on a
checkpoint trained without it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vid2depth.config import Config, LossConfig
from vid2depth.data.dataset import MixedDataset
from vid2depth.models.pose_net import GLOBAL_INTRINSICS_SCALE
from vid2depth.training.checkpoint import load_checkpoint, models_from_state
from vid2depth.training.trainer import forward_losses


def variants(loss: LossConfig) -> dict[str, LossConfig]:
    """The loss configs measured: the checkpoint's, and each weighted term taken out."""
    out = {"total": loss}
    if loss.icp_weight > 0:
        out["without the 3D loss"] = dataclasses.replace(loss, icp_weight=0.0)
    if loss.smoothness_weight > 0:
        out["without smoothness"] = dataclasses.replace(loss, smoothness_weight=0.0)
    if loss.refine_motion > 0:
        out["without the refinement distance"] = dataclasses.replace(loss, refine_motion_weight=0.0)
        out["refinement off"] = dataclasses.replace(loss, refine_motion=0)
    return out


def camera_gradient(checkpoint: Path, batches: int, overrides: Sequence[str] = (), seed: int = 0) -> dict:
    state = load_checkpoint(checkpoint, map_location="cpu")
    depth_net, pose_net, config = models_from_state(state, checkpoint, "cpu")
    if overrides:
        config = config.with_overrides(list(overrides))
    head = pose_net.intrinsics
    if head is None or head.camera is None:
        raise ValueError(f"{checkpoint}: not a checkpoint with a learned global camera (model.intrinsics_head=global)")
    depth_net.train()
    pose_net.train()
    data = MixedDataset(config.data, config.data.train_split, augment=config.data.augment, seed=config.train.seed,
                        load_depth=False)
    K_reference = torch.as_tensor(data.median_intrinsics(), dtype=torch.float32)
    buffers = [b for net in (depth_net, pose_net) for b in net.buffers()]
    saved = [b.clone() for b in buffers]
    z = head.camera
    rng = np.random.default_rng(seed)
    cases = variants(config.loss)
    per_batch: dict[str, list[float]] = {name: [] for name in cases}
    for index in range(batches):
        items = [data[int(i)] for i in rng.choice(len(data), config.train.batch_size, replace=False)]
        images = torch.stack([torch.as_tensor(item["images"]) for item in items])
        K = torch.stack([torch.as_tensor(item["K"]) for item in items]).float()
        for name, loss_config in cases.items():
            with torch.no_grad():
                for buffer, value in zip(buffers, saved):
                    buffer.copy_(value)
            torch.manual_seed(seed * 100003 + index)  # the same turns of the consistency term in every case
            loss, _, _, _ = forward_losses(depth_net, pose_net, images, K, config, "fp32", loss_config,
                                           K_reference=K_reference, rotation_consistency=True)
            (grad,) = torch.autograd.grad(loss, z, allow_unused=True)
            # fx = f0 softplus(s z0) / log 2 (s = GLOBAL_INTRINSICS_SCALE): d log f / d z0 =
            # s sigmoid(s z0) / softplus(s z0), so d loss / d log f = (d loss / d z0) / that.
            scaled = GLOBAL_INTRINSICS_SCALE * z[0].detach()
            dlogf_dz = GLOBAL_INTRINSICS_SCALE * torch.sigmoid(scaled) / F.softplus(scaled)
            per_batch[name].append(0.0 if grad is None else float(grad[0] / dlogf_dz))
    total = np.array(per_batch["total"])
    results = {"checkpoint": str(checkpoint), "batches": batches, "focal": focal_of(head, config), "terms": {}}
    for name, values in per_batch.items():
        v = np.array(values)
        row = {"mean": float(v.mean()), "std": float(v.std()), "sem": float(v.std() / np.sqrt(len(v)))}
        if name.startswith("without "):
            share = total - v
            row["share_mean"], row["share_sem"] = float(share.mean()), float(share.std() / np.sqrt(len(share)))
        results["terms"][name] = row
    return results


def focal_of(head, config: Config) -> float:
    """The learned fx at the frames' size."""
    with torch.no_grad():
        K = head(torch.zeros(1, head.in_channels, 1, 1), config.data.height, config.data.width)
    return float(K[0, 0, 0])


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--batches", type=int, default=30, help="training batches (default 30)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config change, repeatable")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    results = camera_gradient(args.checkpoint, args.batches, args.set)
    print(f"{args.checkpoint}: learned fx {results['focal']:.1f}; d loss / d log f over {args.batches} training batches "
          f"(positive: a descent step shortens the focal length)")
    print("| loss | mean | std | sem | the term's share (sem) |\n|---|---|---|---|---|")
    for name, row in results["terms"].items():
        share = f"{row['share_mean']:+.5f} ({row['share_sem']:.5f})" if "share_mean" in row else "–"
        print(f"| {name} | {row['mean']:+.5f} | {row['std']:.5f} | {row['sem']:.5f} | {share} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
