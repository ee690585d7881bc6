"""Gradient that each loss term sends to the ego-motion network, on batches of the demo's data.

    python scripts/pose_gradients.py DATA_ROOT [--checkpoint CKPT] [--batches 4]

For each term (weighted as in training: reconstruction, SSIM, smoothness, the 3D loss's
transform and residual parts) it prints the RMS of d(term)/d(ego-motion) over the translation
and the rotation components of the `(B, N - 1, 6)` output, and the gradient norm over the pose
network's parameters. DATA_ROOT is a prepared training folder (e.g. the demo's
demo_out/data/street_drive_64x208). Without a checkpoint the networks are freshly initialised
with the demo's CPU model settings at the frame size of DATA_ROOT (its manifest's).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import read_manifest
from vid2depth.demo.pipeline import DemoSettings, Experiment, _config
from vid2depth.losses.total import compute_losses
from vid2depth.models import build_models
from vid2depth.training.checkpoint import load_models


def term_configs(loss):
    """One loss config per term, with every other term weighted 0 (the 3D loss split in two)."""
    off = dict(reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0, icp_weight=0.0)
    return {
        "reconstruction": dataclasses.replace(loss, **{**off, "reconstruction_weight": loss.reconstruction_weight}),
        "ssim": dataclasses.replace(loss, **{**off, "ssim_weight": loss.ssim_weight}),
        "smoothness": dataclasses.replace(loss, **{**off, "smoothness_weight": loss.smoothness_weight}),
        "icp": dataclasses.replace(loss, **{**off, "icp_weight": loss.icp_weight}),
    }


def frame_size(data: Path) -> tuple[int, int]:
    """(height, width) of a synthetic dataset, from its manifest.json."""
    manifest = read_manifest(data)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("synthetic"), dict):
        raise SystemExit(f"{data}: no synthetic dataset's manifest.json here (make one with `vid2depth synth` or the "
                         "demo), or pass --checkpoint")
    return manifest["synthetic"]["height"], manifest["synthetic"]["width"]


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Print the table; returns each term's [RMS dL/dt, RMS dL/dr, |dL/dθ_pose|], means over the batches."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", type=Path)
    parser.add_argument("--checkpoint", type=Path)
    parser.add_argument("--batches", type=int, default=4)
    args = parser.parse_args(argv)
    if args.checkpoint:
        depth_net, pose_net, config = load_models(args.checkpoint, "cpu")
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, roots=(str(args.data),)))
    else:
        height, width = frame_size(args.data)
        # The paper's networks, as the untrained rows of docs/ego_motion.md §3 were measured.
        settings = DemoSettings(out=args.data.parent.parent, device="cpu", height=height, width=width,
                                motion_model="free").resolved()
        config = _config(settings, Experiment(args.data, "street"))
        depth_net, pose_net = build_models(config.model)
    # Training mode as in a step (batch statistics), without updating anything.
    depth_net.train()
    pose_net.train()
    dataset = ExampleDataset(config.data, config.data.train_split, augment=False, seed=0)
    params = list(pose_net.parameters())
    sums: dict[str, list[float]] = {}
    for start in range(0, 4 * args.batches, 4):
        examples = [dataset[i * 7 % len(dataset)] for i in range(start, start + 4)]
        images = torch.stack([torch.as_tensor(e["images"]) for e in examples])
        K = torch.stack([torch.as_tensor(e["K"]) for e in examples])
        batch, frames, _, height, width = images.shape
        flat = depth_net(images.reshape(batch * frames, 3, height, width))
        egomotion = pose_net(images.reshape(batch, frames * 3, height, width))
        per_scale = [d.reshape(batch, frames, 1, *d.shape[-2:]) for d in flat]
        disps = [[d[:, i] for d in per_scale] for i in range(frames)]
        frame_list = [images[:, i] for i in range(frames)]
        for name, loss_config in term_configs(config.loss).items():
            loss, _, _ = compute_losses(frame_list, disps, egomotion, K, loss_config)
            if not loss.requires_grad:
                grads = [torch.zeros_like(egomotion)] + [torch.zeros_like(p) for p in params]
            else:
                grads = torch.autograd.grad(loss, [egomotion, *params], retain_graph=True, allow_unused=True)
            g = grads[0]
            param_norm = torch.sqrt(sum((x**2).sum() for x in grads[1:] if x is not None))
            row = [float(g[..., :3].pow(2).mean().sqrt()), float(g[..., 3:].pow(2).mean().sqrt()), float(param_norm)]
            sums[name] = [a + b for a, b in zip(sums.get(name, [0.0, 0.0, 0.0]), row)]
        output = egomotion.detach()
    print(f"{'term':<16}{'RMS dL/dt':>12}{'RMS dL/dr':>12}{'|dL/dθ_pose|':>14}")
    for name, (t, r, p) in sums.items():
        n = args.batches
        print(f"{name:<16}{t / n:>12.3e}{r / n:>12.3e}{p / n:>14.3e}")
    print(f"last batch's output: |t| mean {output[..., :3].abs().mean():.3e}, |r| mean {output[..., 3:].abs().mean():.3e}")
    return {name: [value / args.batches for value in values] for name, values in sums.items()}


if __name__ == "__main__":
    main()
