"""`vid2depth evaluate depth|pose`: the field's KITTI protocols and the synthetic world's dense truth."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vid2depth.choices import DEFAULT_BATCH_SIZE, DEFAULT_CAPS, DEFAULT_SEQUENCES
from vid2depth.cli import add_precision_flag

PREDICTION_KINDS = ("depth", "disp")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="evaluate depth (KITTI Eigen / synthetic) or ego-motion (KITTI odometry ATE / synthetic)",
        description="Evaluate depth or ego-motion; prints the paper's table layout and optionally writes JSON.",
    )
    which = parser.add_subparsers(dest="target", metavar="TARGET", required=True)

    depth = which.add_parser(
        "depth",
        help="Eigen-split depth metrics (velodyne ground truth) or dense synthetic ground truth",
        description=(
            "KITTI: ground truth from the velodyne scans, Garg crop, per-image median scaling, caps 80 m "
            "and 50 m (the protocol of SfMLearner's and monodepth2's evaluation code). Synthetic: dense "
            "ground truth, no crop."
        ),
    )
    source = depth.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="run this checkpoint's depth network (this or --predictions is required)")
    source.add_argument("--predictions", help="a saved .npy array (N, H, W) in test-list order (or --checkpoint)")
    depth.add_argument("--prediction-kind", choices=PREDICTION_KINDS, default="depth",
                       help="what --predictions holds: depth (SfMLearner's files) or disparity (monodepth2's) "
                            "(default: depth)")
    data = depth.add_mutually_exclusive_group(required=True)
    data.add_argument("--kitti-root", help="KITTI raw root (DATE/DRIVE_sync/..., DATE/calib_*.txt); "
                                           "this or --synthetic is required")
    data.add_argument("--synthetic", help="a synthetic-world dataset or sequence folder (or --kitti-root)")
    depth.add_argument("--test-files", help="test list (default: the 697-frame Eigen list shipped with vid2depth)")
    depth.add_argument("--caps", type=float, nargs="+", default=list(DEFAULT_CAPS),
                       help=f"depth caps in metres (default: {' '.join(f'{c:g}' for c in DEFAULT_CAPS)})")
    _common(depth)
    depth.set_defaults(func=run_depth)

    pose = which.add_parser(
        "pose",
        help="ATE over all snippets of KITTI odometry sequences (or synthetic sequences)",
        description=(
            "Absolute trajectory error over every snippet of the model's length: poses relative to the "
            "snippet's first frame, first frames aligned, one least-squares scale per snippet. Prints "
            "the field's number (SfMLearner's, paper Table 2) and the true RMSE."
        ),
    )
    pose.add_argument("--checkpoint", required=True, help="run this checkpoint's ego-motion network")
    data = pose.add_mutually_exclusive_group(required=True)
    data.add_argument("--kitti-odometry", help="KITTI odometry root (sequences/SS/image_2, poses/SS.txt); "
                                               "this or --synthetic is required")
    data.add_argument("--synthetic", help="a synthetic-world dataset or sequence folder (or --kitti-odometry)")
    pose.add_argument("--sequences", type=_sequences, default=DEFAULT_SEQUENCES,
                      help="odometry sequences, as in `prepare kitti-odometry`: e.g. 09-10 or 09,10 "
                           f"(default: {','.join(DEFAULT_SEQUENCES)})")
    pose.add_argument("--num-frames", "--seq-length", dest="num_frames", type=int,
                      help="snippet length; must equal the model's frame count (default: the model's)")
    _common(pose)
    pose.set_defaults(func=run_pose)


def _sequences(text: str) -> tuple[str, ...]:
    from vid2depth.data.kitti_odometry import parse_sequences

    try:
        return parse_sequences(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", default="test",
                        help="which scenes of a --synthetic dataset: train, val or test (default: the held-out test scenes)")
    parser.add_argument("--json", help="also write the results to this JSON file (folders created; default: none)")
    parser.add_argument("--method", default="vid2depth", help="name in the table's Method column (default: vid2depth)")
    parser.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE,
                        help=f"frames per network call (default {DEFAULT_BATCH_SIZE})")
    parser.add_argument("--device", help="cpu, cuda, ... (default: CUDA when available)")
    add_precision_flag(parser)


def _load_predictions(path: str, kind: str) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prediction file {path} does not exist")
    try:
        predictions = np.load(path, allow_pickle=False)
    except ValueError as error:
        raise ValueError(f"{path}: not a numpy array file ({error})") from None
    if predictions.ndim != 3:
        raise ValueError(f"{path}: predictions must have shape (N, H, W), got {predictions.shape}")
    if kind == "disp":
        if not np.all(predictions > 0):
            raise ValueError(f"{path}: disparity must be positive everywhere")
        predictions = 1.0 / predictions
    return predictions


def run_depth(args: argparse.Namespace) -> int:
    from vid2depth.eval import evaluate as ev
    from vid2depth.eval.depth import format_depth_table, format_region_table, write_json

    _check_json(args)
    if args.kitti_root is not None:
        from vid2depth.eval.kitti_depth import read_test_files

        frames = read_test_files(args.test_files)
        if args.predictions is not None:
            predictions = _load_predictions(args.predictions, args.prediction_kind)
        else:
            depth_net, _, config = _load(args)
            predictions = ev.predict_kitti_depth(
                depth_net, args.kitti_root, frames, config.data.height, config.data.width, args.device, args.batch_size
            )
        results = ev.evaluate_kitti_depth(args.kitti_root, frames, predictions, args.caps)
    else:
        if args.test_files is not None:
            raise ValueError("--test-files applies to --kitti-root only")
        if args.predictions is not None:
            results = ev.evaluate_synthetic_depth_predictions(
                args.synthetic, _load_predictions(args.predictions, args.prediction_kind), args.caps, args.split
            )
        else:
            depth_net, _, config = _load(args)
            results = ev.evaluate_synthetic_depth(
                depth_net, args.synthetic, config.data.height, config.data.width, args.caps, args.device,
                args.batch_size, args.split,
            )
    print(format_depth_table(results, args.method))
    region_table = format_region_table({args.method: results})
    if region_table:
        print(region_table, end="")
    if args.json:
        write_json(results, args.json)
    return 0


def run_pose(args: argparse.Namespace) -> int:
    from vid2depth.eval import evaluate as ev
    from vid2depth.eval.depth import write_json
    from vid2depth.eval.pose import format_ate

    _check_json(args)
    _, pose_net, config = _load(args)
    num_frames = config.model.num_frames
    if args.num_frames is not None and args.num_frames != num_frames:
        raise ValueError(
            f"--num-frames {args.num_frames} does not match the model, which sees {num_frames} frames"
        )
    size = (num_frames, config.data.height, config.data.width, args.device, args.batch_size)
    if args.kitti_odometry is not None:
        results = ev.evaluate_kitti_odometry(pose_net, args.kitti_odometry, args.sequences, *size)
    else:
        results = ev.evaluate_synthetic_pose(pose_net, args.synthetic, *size, split=args.split)
    print(format_ate(results, args.method))
    if args.json:
        write_json(results, args.json)
    return 0


def _check_json(args: argparse.Namespace) -> None:
    """Fail on an unwritable --json before the evaluation rather than after it."""
    from vid2depth.fileio import check_writable

    if args.json is not None:
        check_writable(args.json, "--json")


def _load(args: argparse.Namespace):
    from vid2depth.eval.infer import model_device
    from vid2depth.precision import for_inference
    from vid2depth.training.checkpoint import load_models

    if args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    depth_net, pose_net, config = load_models(args.checkpoint, args.device)
    depth_net, pose_net, _ = for_inference(depth_net, pose_net, args.precision, model_device(depth_net, args.device))
    return depth_net, pose_net, config
