"""`vid2depth infer`: depth, trajectory and point clouds for an image, a folder or a video."""

from __future__ import annotations

import argparse
import sys

from vid2depth.cli import add_precision_flag, intrinsics_arg
from vid2depth.choices import DEFAULT_BATCH_SIZE, DEFAULT_HFOV_DEG, IMAGE_SUFFIXES, INFER_SHAPES, VIDEO_SUFFIXES


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "infer",
        help="depth (.npy + PNG, MP4 for video), trajectory (KITTI/TUM + plot) and PLY point clouds",
        description=(
            "Run a trained checkpoint on an image, a folder of images (sorted by name, one sequence) "
            "or a video. Depth is up to scale. Sequences of at least the model's frame count also get "
            "the chained ego-motion trajectory in KITTI and TUM formats (evo reads both) and a plot. "
            "Frames are named frame_000000, frame_000001, ... for every kind of input; summary.json "
            "maps each name to its source. Outputs are at the frames' own aspect and the training's pixel "
            "scale (--shape native), or as --shape says."
        ),
    )
    parser.add_argument("input", help=f"an image ({', '.join(IMAGE_SUFFIXES)}), a folder of images, "
                                      f"or a video ({', '.join(VIDEO_SUFFIXES)})")
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by `vid2depth train`")
    parser.add_argument("--out", "--output", dest="out", required=True, help="output folder (created)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an earlier run in --out (default: refuse to mix them)")
    parser.add_argument("--ply-frame", type=int, action="append", default=[], metavar="INDEX",
                        help="write a coloured point cloud (PLY) of this frame index; repeatable (default: none)")
    parser.add_argument("--pose-every", type=int, default=1, metavar="N",
                        help="trajectory of every N-th frame: the frame stride the model was trained at "
                             "(prepare --every; default 1)")
    parser.add_argument("--fused-cloud", type=int, nargs="?", const=1, default=None, metavar="K",
                        help="also write cloud.ply: one point cloud of the whole sequence, every K-th trajectory "
                             "frame moved by the ego-motion into the first frame's coordinates (K default 1; "
                             "default: no fused cloud)")
    parser.add_argument("--intrinsics", type=intrinsics_arg, metavar="FX,FY,CX,CY",
                        help="camera intrinsics of the input frames in pixels, for point clouds and, with the "
                             "checkpoint's camera, --shape native's pixel scale (default: the checkpoint's learned "
                             "intrinsics (--learn-intrinsics), else its training intrinsics)")
    parser.add_argument("--hfov", type=float, default=None,
                        help="horizontal field of view of the input frames in degrees, used as --intrinsics is "
                             "when that is not given "
                             f"(default: the checkpoint's learned, else training intrinsics, else {DEFAULT_HFOV_DEG}, the "
                             "paper's phone camera)")
    parser.add_argument("--shape", choices=INFER_SHAPES, default="native",
                        help="how frames meet networks trained at another size, and so the outputs' size: native "
                             "(default), the whole frame at its own aspect resized to the training's pixel scale "
                             "(the training camera's focal length where --intrinsics or --hfov and the checkpoint's "
                             "camera are known, else the training width), a multiple of 8; crops, the upper, middle "
                             "and lower full-width crops at the training aspect that `prepare --crops three` trains "
                             "on, each at the training size, their depths merged at the native size (by the width; "
                             "a frame not taller than the training aspect is one crop, native); squash, the whole "
                             "frame resized to the training size, stretched unless it has the training aspect (the "
                             "behaviour before --shape)")
    parser.add_argument("--squash", dest="shape", action="store_const", const="squash",
                        help="the same as --shape squash")
    parser.add_argument("--fps", type=float,
                        help="frame rate of an image folder, for TUM timestamps (default: the frame index)")
    parser.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE,
                        help=f"frames per network call (default {DEFAULT_BATCH_SIZE})")
    parser.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: CUDA when available)")
    add_precision_flag(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.eval.infer import checkpoint_intrinsics, infer_to_files, model_device
    from vid2depth.fileio import check_writable
    from vid2depth.precision import for_inference
    from vid2depth.training.checkpoint import load_checkpoint, models_from_state

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    check_writable(args.out, "--out")
    state = load_checkpoint(args.checkpoint)
    depth_net, pose_net, config = models_from_state(state, args.checkpoint, args.device)
    depth_net, pose_net, _ = for_inference(depth_net, pose_net, args.precision, model_device(depth_net, args.device))
    known = checkpoint_intrinsics(state)
    train_intrinsics = None if known is None else known[0]
    if args.ply_frame and args.intrinsics is None and args.hfov is None and train_intrinsics is None:
        print(f"vid2depth infer: note: {args.checkpoint} stores no training intrinsics (an older checkpoint); "
              f"point clouds assume a {DEFAULT_HFOV_DEG} degree field of view (give --intrinsics or --hfov)",
              file=sys.stderr)
    summary = infer_to_files(
        depth_net,
        pose_net,
        config.model.num_frames,
        config.data.height,
        config.data.width,
        args.input,
        args.out,
        device=args.device,
        batch_size=args.batch_size,
        ply_frames=args.ply_frame,
        intrinsics=args.intrinsics,
        hfov_deg=args.hfov,
        fps=args.fps,
        train_intrinsics=train_intrinsics,
        overwrite=args.overwrite,
        shape=args.shape,
        pose_every=args.pose_every,
        fused_cloud_every=args.fused_cloud,
    )
    (in_h, in_w), (h, w), (train_h, train_w) = summary["input_size"], summary["output_size"], summary["model_size"]
    crops = summary.get("crops", 1)
    if crops > 1:
        how = f"cut into {crops} crops at the network's {train_w}x{train_h}, their depths merged"
    elif summary["shape"] == "squash":
        how = f"resized to the network's {w}x{h}"
    else:
        how = f"resized to {w}x{h}, their own aspect at the training's pixel scale (set by the {summary['scale_from']})"
    if (in_h, in_w) != (h, w) or crops > 1:
        print(f"input frames of {in_w}x{in_h} were {how}; outputs are at {w}x{h} (--shape {summary['shape']})")
    print(f"{summary['frames']} frame(s) -> {args.out}")
    for kind, paths in summary["outputs"].items():
        print(f"  {kind}: {paths if isinstance(paths, str) else ', '.join(paths)}")
    return 0
