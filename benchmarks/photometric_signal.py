"""How much of the change between neighbouring frames the true geometry explains (issue #36).

Not part of `make bench` (no timing). A depth network learns from the photometric error of a frame
warped into its neighbour with the predicted depth and motion. This script measures, on rendered
frames with exact depth and poses, the two errors that bound what it can learn:

- **true warp**: the median over pixels of |frame k warped into frame k+1 with frame k+1's true
  depth and the true motion − frame k+1| (RGB in [0, 1], averaged over the channels, where the
  warp lands inside frame k), the median over the pairs;
- **no motion**: the same median of |frame k − frame k+1| on the same pixels: the error of a
  network that has learned no depth and no motion.

Their ratio is the share of the frame-to-frame change that correct geometry leaves unexplained
(noise, compression, exposure, blur, haze, view-dependent shading, occlusions, resampling): near 0
a strong signal, near 1 none. For each of the eval family's worlds `--worlds` it renders one short
street as the family renders it (`render_family_sequence`) and again with parts of its imaging
chain or light switched off (`VARIANTS`, outside the family's ranges on purpose), and the demo's
street/drive (`render_sequence`) as the reference. Writes OUT.md (a table) and OUT.json.

    .venv/bin/python benchmarks/photometric_signal.py [--out runs/photometric_signal] [--worlds 0,1,2,10,11,12]
        [--frames 8] [--height 64 --width 208]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from vid2depth.data.synthetic import SynthSettings
from vid2depth.data.synthetic import family as family_module
from vid2depth.data.synthetic.dataset import render_sequence
from vid2depth.data.synthetic.family import FamilySettings, WorldSettings, family_settings, render_family_sequence
from vid2depth.geometry.warp import inverse_warp
from vid2depth.precision import cpu_description

CLEAN = {"noise_std": 0.0, "jpeg_quality": 100, "exposure_jitter": 0.0, "shutter_ms": 0.0}
"""The imaging chain switched off: no sensor noise, no JPEG loss (quality 100), one exposure, no blur."""
VARIANTS: dict[str, tuple[dict, dict]] = {
    "as rendered": ({}, {}),
    "no noise": ({"noise_std": 0.0}, {}),
    "no JPEG loss": ({"jpeg_quality": 100}, {}),
    "steady exposure": ({"exposure_jitter": 0.0}, {}),
    "no blur": ({"shutter_ms": 0.0}, {}),
    "clean imaging": (CLEAN, {}),
    "clean imaging and no haze": (CLEAN, {"haze": 0.0}),
}
"""Each variant's changes of a world's `imaging` and `light` parameters."""
SCENE_SEED = 5
"""The seed of the rendered street of every world and variant (the same street in each variant)."""
DEMO_SEED = 3
"""The seed of the demo world's street."""


def photometric_signal(frames: np.ndarray, depths: np.ndarray, poses: np.ndarray, K: np.ndarray) -> dict[str, float]:
    """The module doc's "true warp" and "no motion" errors of a sequence (`frames` `(N, H, W, 3)`
    uint8, `depths` `(N, H, W)` z-depth, 0 unknown, `poses` `(N, 4, 4)` camera-to-world, `K` `(3, 3)`)
    and their ratio."""
    images = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255
    depth = torch.from_numpy(np.ascontiguousarray(depths, dtype=np.float32))
    poses64 = torch.from_numpy(np.asarray(poses, dtype=np.float64))
    intrinsics = torch.from_numpy(np.asarray(K, dtype=np.float32))[None]
    warp_errors, still_errors = [], []
    for k in range(len(images) - 1):
        T_k_next = (torch.linalg.inv(poses64[k]) @ poses64[k + 1]).float()[None]
        warped, mask = inverse_warp(images[k:k + 1], depth[k + 1][None, None], T_k_next, intrinsics)
        valid = (mask[0, 0] > 0) & (depth[k + 1] > 0)
        warp_errors.append(float((warped[0] - images[k + 1]).abs().mean(0)[valid].median()))
        still_errors.append(float((images[k] - images[k + 1]).abs().mean(0)[valid].median()))
    warp, still = float(np.median(warp_errors)), float(np.median(still_errors))
    return {"true_warp": warp, "no_motion": still, "ratio": warp / still}


def variant_world(world: WorldSettings, imaging: dict, light: dict) -> WorldSettings:
    """`world` with the variant's imaging and light values. They may lie outside the family's
    ranges (quality 100, no blur), so the ranges' check is skipped while the copy is made."""
    check = family_module._check
    family_module._check = lambda params: None
    try:
        return dataclasses.replace(world, imaging=dataclasses.replace(world.imaging, **imaging),
                                   light=dataclasses.replace(world.light, **light))
    finally:
        family_module._check = check


def measure(worlds: Sequence[int], variants: Sequence[str], frames: int, height: int, width: int) -> list[dict]:
    """One row per (world, variant), then the demo's street: the world, the variant and `photometric_signal`."""
    rows = []
    for seed in worlds:
        world = family_settings(seed)
        for name in variants:
            imaging, light = VARIANTS[name]
            sequence = render_family_sequence(FamilySettings(variant_world(world, imaging, light), height, width),
                                              frames, SCENE_SEED)
            rows.append({"world": f"family {seed}", "variant": name,
                         **photometric_signal(sequence.frames, sequence.depths, sequence.poses, sequence.K)})
            print(f"world {seed}, {name}: ratio {rows[-1]['ratio']:.2f}", flush=True)
    demo = render_sequence(SynthSettings(kind="street", motion="drive", height=height, width=width), frames, seed=DEMO_SEED)
    rows.append({"world": "demo street/drive", "variant": "as rendered",
                 **photometric_signal(demo.frames, demo.depths, demo.poses, demo.K)})
    return rows


def markdown(rows: Sequence[dict], frames: int, height: int, width: int) -> str:
    lines = [f"# The photometric signal of correct geometry ({height}×{width}, {frames} frames per world; "
             f"{cpu_description()})", "",
             "| world | variant | true warp | no motion | true warp ÷ no motion |", "|---|---|---|---|---|"]
    lines += [f"| {r['world']} | {r['variant']} | {r['true_warp']:.4f} | {r['no_motion']:.4f} | {r['ratio']:.2f} |"
              for r in rows]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/photometric_signal"), help="writes OUT.md and OUT.json")
    parser.add_argument("--worlds", default="0,1,2,10,11,12", help="seeds of the eval family's worlds")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"of {','.join(VARIANTS)}")
    parser.add_argument("--frames", type=int, default=8, help="frames rendered per world and variant (>= 2)")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=208)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    variants = [name.strip() for name in args.variants.split(",") if name.strip()]
    unknown = [name for name in variants if name not in VARIANTS]
    if unknown or args.frames < 2:
        parser.error(f"--variants: choose from {','.join(VARIANTS)}" if unknown else "--frames must be >= 2")
    worlds = [int(seed) for seed in args.worlds.split(",") if seed.strip()]
    rows = measure(worlds, variants, args.frames, args.height, args.width)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    text = markdown(rows, args.frames, args.height, args.width)
    args.out.with_suffix(".md").write_text(text)
    print(text, flush=True)
    return rows


if __name__ == "__main__":
    main()
