"""`vid2depth fit VIDEO... --out DIR`: depth, camera motion and a fused point cloud of your own video."""

from __future__ import annotations

import argparse
from pathlib import Path

from vid2depth.cli import add_precision_flag, intrinsics_arg


def register(subparsers: argparse._SubParsersAction) -> None:
    from vid2depth.fit import DEFAULT_BUDGET_S, RECIPES

    parser = subparsers.add_parser(
        "fit",
        help="one command from your own video to depth, camera motion and a point cloud",
        description=(
            "Learn depth and ego-motion from one or several videos (or image folders) and apply them to "
            "every frame: prepare (the frame stride from the measured parallax), train (the recipe from the "
            "measured motion: a car's drive or a hand-held camera; the camera learned when not given), then "
            "infer at the video's own aspect. Writes into --out: data/ and run/ (the prepared examples and "
            "the training run), per input NAME/ (depth/*.npy and *.png, depth.mp4, trajectory_kitti.txt, "
            "trajectory_tum.txt, trajectory.png, cloud.ply: one fused point cloud of the video), "
            "intrinsics.txt, fit.json (every choice and measurement) and report.html. Depth, trajectory and "
            "cloud share one unknown monocular scale."
        ),
    )
    parser.add_argument("inputs", nargs="+", type=Path, metavar="VIDEO_OR_FOLDER",
                        help="video files, or folders of images (one sequence each, sorted by name)")
    parser.add_argument("--out", "--output", dest="out", required=True, type=Path, help="output folder")
    parser.add_argument("--budget", type=float, default=None, metavar="SECONDS",
                        help=f"training seconds (default {DEFAULT_BUDGET_S:g} when --steps is not given)")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: the --budget alone)")
    parser.add_argument("--recipe", choices=tuple(RECIPES), default=None,
                        help="training recipe (default: chosen from the measured motion and printed: hand-held "
                             "for a camera that turns as much as it travels, else vehicle)")
    camera = parser.add_mutually_exclusive_group()
    camera.add_argument("--intrinsics", type=intrinsics_arg, metavar="FX,FY,CX,CY",
                        help="camera intrinsics of the input frames in pixels (default: EXIF for image folders, "
                             "else learned in training)")
    camera.add_argument("--hfov", type=float, metavar="DEG",
                        help="horizontal field of view, principal point at the centre (default: as --intrinsics)")
    parser.add_argument("--every", type=int, default=None,
                        help="frame stride (default: measured from the parallax per input)")
    parser.add_argument("--height", type=int, help="training frame height (default: chosen for the device)")
    parser.add_argument("--width", type=int, help="training frame width (default: chosen for the device)")
    parser.add_argument("--width-mult", type=float,
                        help="depth-network width (default: 0.25 on a CPU, 1.0 on a GPU)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    parser.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: CUDA when available)")
    add_precision_flag(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of the training (default 0)")
    parser.add_argument("--shape", choices=("native", "crops", "squash"), default="native",
                        help="inference frame shape: native (the video's aspect at the training scale; default), "
                             "crops (the training crops, merged) or squash (the training size)")
    parser.add_argument("--cloud-every", type=int, default=1, metavar="K",
                        help="fuse every K-th frame of the trajectory into cloud.ply (default 1)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                        help="override one training config field (repeatable; default: none)")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--resume", action="store_true",
                       help="continue the fit in --out: train on from its last checkpoint, then infer again")
    start.add_argument("--init-from", type=Path, metavar="CHECKPOINT",
                       help="start training from this checkpoint's weights (default: none)")
    parser.add_argument("--overwrite", action="store_true", help="start over in a non-empty --out")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.fit import FitSettings, fit

    settings = FitSettings(
        inputs=tuple(args.inputs), out=args.out, budget_s=args.budget, steps=args.steps, recipe=args.recipe,
        intrinsics=args.intrinsics, hfov_deg=args.hfov, every=args.every, height=args.height, width=args.width,
        width_mult=args.width_mult, lr=args.lr, device=args.device, precision=args.precision, seed=args.seed,
        shape=args.shape, cloud_every=args.cloud_every, overrides=tuple(args.overrides), resume=args.resume,
        init_from=args.init_from, overwrite=args.overwrite,
    )
    result = fit(settings)
    record = result.record
    print(f"recipe {record['choices']['recipe']}, {record['training']['steps']} steps, "
          f"{record['timings_s']['total']:.0f} s -> {result.out}")
    for name, summary in record["outputs"]["inputs"].items():
        print(f"  {name}: {summary['frames']} frames at {summary.get('output_size', summary['model_size'])}; "
              f"{', '.join(summary['outputs'])}")
    for warning in record["warnings"]:
        print(f"vid2depth fit: {warning}")
    print(f"  report: {record['report']}")
    return 0
