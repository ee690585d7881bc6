"""Can the ego-motion network learn to measure rotation when that is all there is to learn?

    python scripts/pose_rotation_probe.py --data DATA_ROOT [--steps 300] [--norm batch] [--every 50]
        [--motion-features stack] [--loss photometric]

A fresh `PoseNet` is trained alone on stacks made of one training frame turned three ways: each
frame of a stack is the same picture seen by a camera turned by its own random rotation (every
angle uniform in +-`--max-angle` radians), made with the exact homography of
`vid2depth.data.augment.rotate_cameras`. For a pure rotation every depth is exact, so the
photometric loss (reconstruction + SSIM, the training weights, a constant depth) supervises the
rotation and nothing else. Every `--every` steps it prints the loss and the yaw response on the
held-out test scene (`benchmarks/ego_motion_long.py`'s `yaw_response`: 1 when the network
measures the rotation between the frames, 0 when it ignores it). DATA_ROOT is the demo's
prepared street data (e.g. demo_out/data/street_drive_64x208).

With `--loss consistency` the network is trained instead on real three-frame training snippets
by the rotation-consistency loss alone (`vid2depth.losses.rotation`, the loss
`train.rotation_pretrain_steps` trains on): the snippet and a copy with each frame turned by its
own random rotation of up to `--max-angle` per axis must get motions that differ by exactly those
rotations. The loss printed is then that term (about 0.3 to 0.6 for a network blind to rotation).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from ego_motion_long import yaw_response  # noqa: E402

from vid2depth.config import Config  # noqa: E402
from vid2depth.data.augment import rotate_cameras  # noqa: E402
from vid2depth.data.synthetic import load_sequence  # noqa: E402
from vid2depth.eval.evaluate import synthetic_sequence_dirs  # noqa: E402
from vid2depth.losses.rotation import rotation_consistency_loss, turned_snippets  # noqa: E402
from vid2depth.losses.total import compute_losses  # noqa: E402
from vid2depth.models.blocks import NORMS  # noqa: E402
from vid2depth.models.pose_net import MOTION_FEATURES, OUTPUT_SCALE, PoseNet  # noqa: E402

BATCH = 4
NUM_FRAMES = 3


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the demo's prepared street data folder")
    parser.add_argument("--steps", type=int, default=300, help="training steps (default 300)")
    parser.add_argument("--every", type=int, default=50, help="steps between reports (default 50)")
    parser.add_argument("--norm", choices=NORMS, default="batch", help="the pose network's normalisation (default batch)")
    parser.add_argument("--max-angle", type=float, default=0.02, help="largest angle per axis and frame, radians (default 0.02)")
    parser.add_argument("--motion-features", choices=MOTION_FEATURES, default="stack",
                        help="what the ego-motion network's convs see (default stack, the paper's)")
    parser.add_argument("--loss", choices=("photometric", "consistency"), default="photometric",
                        help="photometric: one frame turned three ways, the photometric loss (default); "
                             "consistency: real snippets, the rotation-consistency loss")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    args = parser.parse_args(argv)

    train = [load_sequence(d) for d in synthetic_sequence_dirs(args.data, "train")]
    test = load_sequence(synthetic_sequence_dirs(args.data, "test")[0])
    height, width = train[0].frames.shape[1:3]
    K = torch.as_tensor(train[0].K, dtype=torch.float64)
    frames = torch.from_numpy(np.concatenate([s.frames for s in train])).permute(0, 3, 1, 2).double() / 255.0
    # Snippet starts that stay inside one sequence.
    offsets = np.cumsum([0] + [len(s.frames) for s in train])
    starts = np.concatenate([np.arange(a, b - NUM_FRAMES + 1) for a, b in zip(offsets[:-1], offsets[1:])])

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    net = PoseNet(NUM_FRAMES, 1.0, args.norm, motion_features=args.motion_features)
    optimizer = torch.optim.Adam(net.parameters(), lr=args.lr)
    loss_config = dataclasses.replace(Config().loss, icp_weight=0.0, smoothness_weight=0.0)
    disps = [[torch.full((BATCH, 1, height >> s, width >> s), 0.1) for s in range(loss_config.num_scales)]
             for _ in range(NUM_FRAMES)]
    K_batch = K.float().expand(BATCH, 3, 3)
    rows = []
    for step in range(args.steps + 1):
        if step % args.every == 0:
            rows.append({"step": step, "yaw_response": yaw_response(net, test.frames, test.K, height, width)})
        if step == args.steps:
            break
        net.train()
        if args.loss == "consistency":
            picks = rng.choice(starts, BATCH)
            snippets = torch.stack([frames[i:i + NUM_FRAMES] for i in picks]).float()  # (B, N, 3, H, W)
            original, turned, angles = turned_snippets(snippets, K_batch, args.max_angle)
            motion = net(torch.cat([original, turned]))
            loss = rotation_consistency_loss(*motion.chunk(2), angles, OUTPUT_SCALE)
        else:
            picks = rng.integers(0, len(frames), BATCH)
            stacks = torch.stack([
                rotate_cameras(frames[i].expand(NUM_FRAMES, -1, -1, -1), K,
                               torch.from_numpy(rng.uniform(-args.max_angle, args.max_angle, (NUM_FRAMES, 3))))
                for i in picks
            ]).float()  # (B, N, 3, H, W)
            egomotion = net(stacks.reshape(BATCH, NUM_FRAMES * 3, height, width))
            loss, _, _ = compute_losses([stacks[:, j] for j in range(NUM_FRAMES)], disps, egomotion, K_batch, loss_config)
        if step % args.every == 0:
            rows[-1]["loss"] = float(loss.detach())
            print(f"step {step:4d}: loss {rows[-1]['loss']:.4f}, yaw response {rows[-1]['yaw_response']:+.3f}", flush=True)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    print(f"step {args.steps:4d}: yaw response {rows[-1]['yaw_response']:+.3f}", flush=True)
    return rows


if __name__ == "__main__":
    main()
