"""`vid2depth prepare SOURCE --input PATH --out DIR`: training examples from KITTI, Cityscapes or any video."""

from __future__ import annotations

import argparse
from pathlib import Path

from vid2depth.cli import intrinsics_arg, warn_frame_size

SOURCES: tuple[str, ...] = ("kitti-raw", "kitti-odometry", "cityscapes", "video")


def _every_or_auto(text: str) -> int | str:
    """`--every` of `prepare video`: a stride, or "auto" (chosen from the measured parallax)."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or 'auto', got {text!r}") from None


def _common(parser: argparse.ArgumentParser, every_default: int, every_auto: bool = False) -> None:
    from vid2depth.choices import default_workers

    parser.add_argument("--input", required=True, type=Path, help="dataset root, video file or folder")
    parser.add_argument("--out", "--output", dest="out", required=True, type=Path,
                        help="output folder (created; a re-run with the same settings skips finished examples)")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a folder that holds other data or data prepared with other settings, "
                             "rewriting every example (default: refuse)")
    parser.add_argument("--height", type=int, default=128, help="output frame height (default 128)")
    parser.add_argument("--width", type=int, default=416, help="output frame width (default 416)")
    parser.add_argument("--num-frames", "--seq-length", dest="num_frames", type=int, default=3,
                        help="frames per example (default 3)")
    auto = (", or 'auto': each stream's from the parallax measured on its first frames, rotation taken "
            "out (reported in the manifest)") if every_auto else ""
    parser.add_argument("--every", type=_every_or_auto if every_auto else int, default=every_default,
                        help=f"use every N-th frame{auto} (default {every_default})")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="share of examples in val.txt (default 0.1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the train/val choice (default 0)")
    parser.add_argument("--workers", type=int, default=default_workers(),
                        help="parallel processes (default: all cores)")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "prepare",
        help="turn KITTI, Cityscapes or any video into training examples",
        description=(
            "Write 3-frame training examples in the release's layout (frames side by side in one JPEG, "
            "the 3x3 intrinsics of the resized frame in FRAME_cam.txt, train.txt/val.txt of 'folder frame' "
            "lines) plus manifest.json with counts, settings and every skipped input."
        ),
    )
    sources = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)

    raw = sources.add_parser("kitti-raw", help="KITTI raw drives (date folders with calib_cam_to_cam.txt)",
                             description="Cameras 02 and 03 as separate streams; Eigen test scenes and "
                                         "the published static frames left out.")
    _common(raw, every_default=1)

    odometry = sources.add_parser("kitti-odometry", help="KITTI odometry sequences (sequences/NN/image_2)")
    _common(odometry, every_default=1)
    odometry.add_argument("--sequences", default="00-08",
                          help="sequences to prepare, e.g. 00-08 or 00,02,05-07 (default 00-08; 09-10 are held out)")

    cityscapes = sources.add_parser("cityscapes", help="Cityscapes leftImg8bit_sequence with camera JSON",
                                    description="Bottom 25%% (car hood) cropped, every 2nd frame.")
    _common(cityscapes, every_default=2)
    cityscapes.add_argument("--splits", default="train", help="comma-separated splits (default train)")

    video = sources.add_parser("video", help="a video file, a folder of videos, or a folder of images")
    _common(video, every_default=1, every_auto=True)
    video.add_argument("--fps", type=float,
                       help="sample frames at this rate by timestamp (default: none, use --every)")
    camera = video.add_mutually_exclusive_group()
    camera.add_argument("--hfov", type=float, metavar="DEG",
                        help="horizontal field of view; principal point at the centre (default: none)")
    camera.add_argument("--cam", type=Path, metavar="FILE",
                        help="file of the 9 numbers of the 3x3 intrinsics (default: none)")
    camera.add_argument("--intrinsics", type=intrinsics_arg, metavar="FX,FY,CX,CY",
                        help="intrinsics of the original frame in pixels (default: none; image folders may use "
                             "the EXIF focal length)")
    camera.add_argument("--unknown-intrinsics", action="store_true",
                        help="nobody knows the camera: the examples carry a nominal 60 degree field of view and the "
                             "manifest marks the intrinsics unknown, so `train` needs --learn-intrinsics "
                             "(default: off)")
    video.add_argument("--crops", choices=("none", "three"), default="none",
                       help="three: the release's upper/middle/lower crops of frames taller than the output aspect "
                            "(default none)")
    video.add_argument("--static-threshold", type=float, default=None, metavar="T",
                       help="drop frames whose mean absolute difference to the last kept frame is below T "
                            "(intensities in [0,1]; default 0.01; 0 keeps all)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.data.prepare import PrepareSettings
    from vid2depth.fileio import check_writable

    settings = PrepareSettings(
        height=args.height, width=args.width, seq_length=args.num_frames,
        val_fraction=args.val_fraction, seed=args.seed, workers=args.workers, overwrite=args.overwrite,
    )
    if not args.input.exists():
        raise FileNotFoundError(f"{args.input}: input does not exist")
    check_writable(args.out, "--out")
    warn_frame_size(args.height, args.width)
    if args.source == "kitti-raw":
        from vid2depth.data.kitti_raw import prepare_kitti_raw

        result = prepare_kitti_raw(args.input, args.out, settings, every=args.every)
    elif args.source == "kitti-odometry":
        from vid2depth.data.kitti_odometry import parse_sequences, prepare_kitti_odometry

        result = prepare_kitti_odometry(args.input, args.out, settings, parse_sequences(args.sequences), args.every)
    elif args.source == "cityscapes":
        from vid2depth.data.cityscapes import prepare_cityscapes

        splits = tuple(s.strip() for s in args.splits.split(",") if s.strip())
        result = prepare_cityscapes(args.input, args.out, settings, splits, args.every)
    else:
        from vid2depth.data.video import DEFAULT_STATIC_THRESHOLD, camera_spec, prepare_video

        allow_exif = Path(args.input).is_dir()
        camera = camera_spec(args.intrinsics, args.cam, args.hfov, allow_exif=allow_exif,
                             unknown=args.unknown_intrinsics)
        threshold = DEFAULT_STATIC_THRESHOLD if args.static_threshold is None else args.static_threshold
        result = prepare_video(args.input, args.out, settings, camera, args.every, args.fps, args.crops, threshold)
    counts = result.manifest["counts"]
    print(
        f"{result.root}: {counts['examples']} examples ({result.train} train, {result.val} val; "
        f"{result.written} written, {result.existing} already complete) from {counts['streams']} stream(s); "
        f"{counts['skipped_inputs']} input(s) skipped, see manifest.json"
    )
    for note in result.manifest.get("notes", []):
        print(f"note: {note}")
    return 0
