"""`vid2depth export --out DIR`: both networks to ONNX with a dynamic batch dimension, and with
`--int8` also the depth network quantized to 8 bits for ONNX Runtime."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export the depth and ego-motion networks to ONNX",
        description=(
            "Write depth_net.onnx (image (B,3,H,W) in [0,1] -> depth (B,1,H,W)), pose_net.onnx "
            "(frames (B,3N,H,W) -> egomotion (B,N-1,6)) and onnx_models.json. The batch dimension is "
            "dynamic; H and W are the checkpoint's training size. With --int8 also depth_net_int8.onnx, "
            "statically quantized by ONNX Runtime and calibrated on --calibration frames."
        ),
    )
    parser.add_argument("--checkpoint", required=True, help="checkpoint written by `vid2depth train`")
    parser.add_argument("--out", "--output", "--onnx", dest="out", required=True, metavar="OUT_DIR",
                        help="output folder of the ONNX files (created; --onnx is the older name)")
    parser.add_argument("--int8", action="store_true",
                        help="also write depth_net_int8.onnx, quantized to 8 bits (static, ONNX Runtime)")
    parser.add_argument("--calibration", metavar="PATH",
                        help="frames to calibrate --int8 on: an image, a folder of images or a video, like "
                             "the input of `infer` (default: 16 frames rendered from the synthetic world)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.eval.export import export_onnx, synthetic_calibration_frames
    from vid2depth.eval.infer import images_to_tensor, load_frames
    from vid2depth.fileio import check_writable
    from vid2depth.training.checkpoint import load_models

    if args.calibration is not None and not args.int8:
        raise ValueError("--calibration applies to --int8 only")
    check_writable(args.out, "--out")
    depth_net, pose_net, config = load_models(args.checkpoint, "cpu")
    height, width = config.data.height, config.data.width
    calibration = None
    if args.int8:
        # Read (and so checked) before the export writes anything.
        frames = load_frames(args.calibration)[0] if args.calibration else synthetic_calibration_frames(height, width)
        calibration = images_to_tensor(frames, height, width).numpy()
    paths = export_onnx(depth_net, pose_net, args.out, height, width, config.model.num_frames, calibration)
    for key, path in paths.items():
        print(f"{key}: {path}")
    return 0
