"""`vid2depth infer`: depth, trajectory and point clouds for an image, a folder or a video."""

from __future__ import annotations

import argparse

from vid2depth.eval.infer import DEFAULT_BATCH_SIZE, DEFAULT_HFOV_DEG, infer_to_files


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "infer",
        help="depth (.npy + PNG, MP4 for video), trajectory (KITTI/TUM + plot) and PLY point clouds",
        description=(
            "Run a trained checkpoint on an image, a folder of images (sorted by name, one sequence) "
            "or a video. Depth is up to scale. Sequences of at least the model's frame count also get "
            "the chained ego-motion trajectory in KITTI and TUM formats (evo reads both) and a plot."
        ),
    )
    parser.add_argument("input", help="an image, a folder of images, or a video (.mp4, .avi, .mov, .mkv, .webm)")
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by `vid2depth train`")
    parser.add_argument("--output", required=True, help="output folder (created)")
    parser.add_argument("--ply-frame", type=int, action="append", default=[], metavar="INDEX",
                        help="write a coloured point cloud (PLY) of this frame index; repeatable")
    parser.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="camera intrinsics of the input frames in pixels (point clouds only)")
    parser.add_argument("--hfov", type=float, default=DEFAULT_HFOV_DEG,
                        help="horizontal field of view in degrees when --intrinsics is not given "
                             f"(default {DEFAULT_HFOV_DEG}, the paper's phone camera)")
    parser.add_argument("--fps", type=float, help="frame rate of an image folder, for TUM timestamps")
    parser.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE)
    parser.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: CUDA when available)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.training.checkpoint import load_models

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    depth_net, pose_net, config = load_models(args.checkpoint, args.device)
    summary = infer_to_files(
        depth_net,
        pose_net,
        config.model.num_frames,
        config.data.height,
        config.data.width,
        args.input,
        args.output,
        device=args.device,
        batch_size=args.batch_size,
        ply_frames=args.ply_frame,
        intrinsics=args.intrinsics,
        hfov_deg=args.hfov,
        fps=args.fps,
    )
    print(f"{summary['frames']} frame(s) -> {args.output}")
    for kind, paths in summary["outputs"].items():
        print(f"  {kind}: {paths if isinstance(paths, str) else ', '.join(paths)}")
    return 0
