"""`vid2depth export --out DIR`: both networks to ONNX with a dynamic batch dimension."""

from __future__ import annotations

import argparse

from vid2depth.eval.export import export_onnx


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export the depth and ego-motion networks to ONNX",
        description=(
            "Write depth_net.onnx (image (B,3,H,W) in [0,1] -> depth (B,1,H,W)), pose_net.onnx "
            "(frames (B,3N,H,W) -> egomotion (B,N-1,6)) and onnx_models.json. The batch dimension is "
            "dynamic; H and W are the checkpoint's training size."
        ),
    )
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by `vid2depth train`")
    parser.add_argument("--out", "--output", "--onnx", dest="out", required=True, metavar="OUT_DIR",
                        help="output folder of the ONNX files (created; --onnx is the older name)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.fileio import check_writable
    from vid2depth.training.checkpoint import load_models

    check_writable(args.out, "--out")
    depth_net, pose_net, config = load_models(args.checkpoint, "cpu")
    paths = export_onnx(
        depth_net, pose_net, args.out, config.data.height, config.data.width, config.model.num_frames
    )
    for key, path in paths.items():
        print(f"{key}: {path}")
    return 0
