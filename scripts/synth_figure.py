"""Draw a few synthetic frames with their ground-truth depth: docs/images/synth_frames.png.

    python scripts/synth_figure.py [--out docs/images/synth_frames.png] [--height 128 --width 416]

Two frames of a street scene seen while driving and two of a park seen from a hand-held camera,
each beside its depth map (inverse depth, so near is bright; sky, which has no depth, is black),
rendered at the synthetic world's default size (its smoke test renders a tiny one).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from vid2depth.data.synthetic import SynthSettings, render_sequence  # noqa: E402

ROWS = (("street", "drive", 7, (0, 12)), ("park", "handheld", 5, (0, 12)))


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """Inverse depth in magma, scaled 0..1/2 m^-1; invalid (0) black."""
    inverse = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0.0)
    rgb = plt.get_cmap("magma")(np.clip(inverse / 0.5, 0.0, 1.0) ** 0.5)[..., :3]
    return np.where((depth > 0)[..., None], rgb, 0.0)


def main(argv: list[str] | None = None) -> None:
    defaults = SynthSettings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images/synth_frames.png"))
    parser.add_argument("--height", type=int, default=defaults.height, help=f"frame height (default: {defaults.height})")
    parser.add_argument("--width", type=int, default=defaults.width, help=f"frame width (default: {defaults.width})")
    args = parser.parse_args(argv)
    panels = []
    for kind, motion, seed, frames in ROWS:
        settings = SynthSettings(kind=kind, motion=motion, height=args.height, width=args.width)
        sequence = render_sequence(settings, max(frames) + 1, seed=seed)
        for k in frames:
            panels.append((f"{kind} / {motion}, frame {k}", sequence.frames[k], sequence.depths[k]))
    fig, axes = plt.subplots(len(panels), 2, figsize=(8.6, 1.45 * len(panels)), dpi=100)
    for row, (title, frame, depth) in zip(axes, panels):
        row[0].imshow(frame)
        row[0].set_title(title, fontsize=8, loc="left")
        row[1].imshow(depth_to_rgb(depth))
        valid = depth[depth > 0]
        row[1].set_title(f"depth {valid.min():.1f}-{valid.max():.0f} m (inverse shown, sky black)", fontsize=8,
                         loc="left")
        for ax in row:
            ax.axis("off")
    fig.tight_layout(pad=0.3)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    plt.close(fig)
    # A 256-colour palette keeps the committed PNG small at no visible cost.
    with Image.open(args.out) as image:
        image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
