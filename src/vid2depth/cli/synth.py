"""`vid2depth synth`: render a synthetic dataset with ground-truth depth and poses."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vid2depth.cli import warn_frame_size
from vid2depth.choices import FAMILIES, MOTION_KINDS, SCENE_KINDS

DEMO_WORLD_FLAGS: dict[str, str] = {
    "kind": "--kind", "motion": "--motion", "hfov": "--hfov", "camera_height": "--camera-height",
    "camera_pitch": "--camera-pitch", "exposure_jitter": "--exposure-jitter", "every": "--every",
}
"""The flags that set what a family world draws itself (their parser defaults are None)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="render a synthetic video dataset with exact depth and poses",
        description="Render procedural scenes seen by a moving camera and write them in the training "
        "format, with ground-truth depth, KITTI-format poses and held-out test scenes. Re-running with "
        "the same settings resumes (complete scenes are skipped). With --family, the world (camera, car, "
        "streets, light and imaging) is drawn from the family's ranges by --seed (docs/worlds.md) and written "
        "to OUT/world.json.",
    )
    parser.add_argument("--out", "--output", dest="out", type=Path, required=True, help="output folder")
    parser.add_argument("--family", choices=FAMILIES, default=None,
                        help="render world --seed of this family of evaluation worlds (docs/worlds.md); the flags "
                        "--kind to --every describe the demo's world and do not go with it (default: none, the "
                        "demo's world)")
    parser.add_argument("--kind", choices=SCENE_KINDS, default=None, help="scene kind (default: street)")
    parser.add_argument("--motion", choices=MOTION_KINDS, default=None, help="camera motion (default: drive)")
    parser.add_argument("--scenes", type=int, default=4, help="training scenes (default: 4)")
    parser.add_argument("--val-scenes", type=int, default=1, help="validation scenes (default: 1)")
    parser.add_argument("--test-scenes", type=int, default=1, help="held-out test scenes (default: 1)")
    parser.add_argument("--frames", type=int, default=100, help="frames per scene, >= 3 (default: 100)")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed; with --family, the world's number (default: 0)")
    parser.add_argument("--height", type=int, default=128, help="frame height (default: 128)")
    parser.add_argument("--width", type=int, default=416, help="frame width (default: 416)")
    parser.add_argument("--hfov", type=float, default=None,
                        help="horizontal field of view in degrees (default: 81 for drive, 50.9 for handheld and bike)")
    parser.add_argument("--camera-height", type=float, default=None, metavar="METRES",
                        help="mean camera height above the ground (default: the motion's: 1.65 drive, 1.4 handheld, 1.3 bike)")
    parser.add_argument("--camera-pitch", type=float, default=None, metavar="DEGREES",
                        help="mean camera pitch, negative looks down (default: the motion's: 0 drive, -3 handheld and bike)")
    parser.add_argument("--exposure-jitter", type=float, default=None,
                        help="std of the per-frame log exposure gain (default: 0, off)")
    parser.add_argument("--moving-objects", type=int, default=0, metavar="N",
                        help="moving vehicles per scene, street and family worlds only: lead cars in the "
                        "camera's lane at its speed, oncoming and crossing cars, with masks in "
                        "sequences/<scene>/moving/ (default: 0, a static world)")
    parser.add_argument("--every", type=int, default=None, metavar="N",
                        help="keep every Nth frame of the motion, the frame stride of prepare video --every "
                        "(default: 1, every frame)")
    parser.add_argument("--video", action="store_true", help="also write sequences/<scene>/video.mp4")
    parser.add_argument("--image-format", choices=("jpg", "png"), default="jpg",
                        help="image format of the training examples (default: jpg)")
    parser.add_argument("--workers", type=int, default=1,
                        help="scenes rendered in parallel processes (default: 1; one per CPU core is fastest)")
    parser.add_argument("--overwrite", action="store_true",
                        help="write into a non-empty folder that is not a dataset with these settings")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vid2depth.data.synthetic import SynthSettings, generate_dataset
    from vid2depth.data.synthetic.family import FamilySettings, family_settings, generate_family_dataset
    from vid2depth.fileio import check_writable

    check_writable(args.out, "--out")
    if args.family is not None:
        given = [flag for name, flag in DEMO_WORLD_FLAGS.items() if getattr(args, name) is not None]
        if given:
            raise ValueError(f"a --family world draws its own camera, motion and scene: drop {', '.join(given)}")
        settings = FamilySettings(family_settings(args.seed, args.family), height=args.height, width=args.width,
                                  moving_objects=args.moving_objects)
    else:
        settings = SynthSettings(kind=args.kind or "street", motion=args.motion or "drive", height=args.height,
                                 width=args.width, hfov_deg=args.hfov, camera_height=args.camera_height,
                                 camera_pitch_deg=args.camera_pitch,
                                 exposure_jitter=0.0 if args.exposure_jitter is None else args.exposure_jitter,
                                 moving_objects=args.moving_objects, every=1 if args.every is None else args.every)
    warn_frame_size(args.height, args.width)
    counts = dict(num_scenes=args.scenes, frames_per_scene=args.frames, num_val_scenes=args.val_scenes,
                  num_test_scenes=args.test_scenes, write_videos=args.video, overwrite=args.overwrite,
                  image_format=args.image_format, workers=args.workers)
    if args.family is not None:
        manifest = generate_family_dataset(args.out, settings, **counts)
    else:
        manifest = generate_dataset(args.out, settings, seed=args.seed, **counts)
    print(f"wrote {args.out}: {json.dumps(manifest['counts'])} examples")
    return 0
