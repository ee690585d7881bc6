"""`vid2depth train`: learn depth and ego-motion from a prepared data folder.

The config is built in this order: defaults (or, with `--resume`, the run's own
config.yaml), then the frame size and count of the data's manifest.json (where neither a flag,
`--config` nor `--set` gives them), then `--config FILE.yaml`, then `--hand-held`'s or
`--vehicle`'s recipe (`vid2depth.config.HAND_HELD`, `VEHICLE`), then the convenience flags (and
with `--vehicle` and a learned camera, `VEHICLE_LEARNED_CAMERA`: no mount), then `--set a.b=c`
items.
`--print-config` prints the result and exits. `--init-from CHECKPOINT` (fine-tuning) takes only
the weights from the checkpoint, never its config, and excludes `--resume`.

Exit codes: 0 when training finished, reached its step or time budget, or stopped on SIGTERM
after writing a checkpoint (resume it with `--resume`); 2 for bad input (config, data, run
folder); 3 when training stopped after too many non-finite steps in a row.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import yaml

from vid2depth.cli import add_precision_flag
from vid2depth.config import (
    HAND_HELD,
    ICP_CORRESPONDENCES,
    ICP_METRICS,
    VEHICLE,
    VEHICLE_LEARNED_CAMERA,
    Config,
    config_to_yaml,
    load_config,
)

EXIT_DIVERGED = 3

# Convenience flag -> dotted config field(s). Each flag is only applied when given.
FLAG_FIELDS: dict[str, str | tuple[str, ...]] = {
    "num_frames": ("data.num_frames", "model.num_frames"),
    "epochs": "train.epochs",
    "batch_size": "train.batch_size",
    "lr": "train.lr",
    "max_steps": "train.max_steps",
    "time_budget_s": "train.time_budget_s",
    "device": "train.device",
    "precision": "train.precision",
    "seed": "train.seed",
    "height": "data.height",
    "width": "data.width",
    "num_workers": "data.num_workers",
    "width_mult": "model.width",
    "icp_weight": "loss.icp_weight",
    "icp_metric": "loss.icp_metric",
    "icp_correspondence": "loss.icp_correspondence",
    "icp_iterations": "loss.icp_iterations",
    "use_ssim": "loss.use_ssim",
    "use_principled_masks": "loss.use_principled_masks",
    "augment": "data.augment",
    "deterministic": "train.deterministic",
    "learn_intrinsics": "model.learn_intrinsics",
}
# The flags whose value a prepared dataset's manifest.json fixes.
MANIFEST_FLAGS: tuple[str, ...] = ("num_frames", "height", "width")


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train the depth and ego-motion networks",
        description="Train on a prepared data folder (train.txt, val.txt, examples) and write a run folder: "
        "config.yaml, checkpoints/{last,best}.pt, tensorboard/, metrics.jsonl, train_log.jsonl.",
    )
    parser.add_argument("--data", type=Path, action="append",
                        help="prepared data folder (default: none; required unless --resume); repeat it to train "
                        "on several folders (sampling weights: --set data.weights=[...])")
    parser.add_argument("--out", "--output", dest="out", type=Path,
                        help="run folder to write (or to resume); required unless --print-config (default: none)")
    parser.add_argument("--config", type=Path,
                        help="YAML file with config groups data/model/loss/train (default: none)")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    start.add_argument("--init-from", type=Path, metavar="CHECKPOINT",
                       help="start a new run from this checkpoint's weights (fine-tuning: fresh optimizer, step 0, "
                       "this run's config; the architecture must match) (default: none)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the resolved config as YAML and exit without training")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="GROUP.FIELD=VALUE",
        help="override one config field, e.g. --set train.lr=1e-4 (repeatable; default: none)",
    )
    parser.add_argument("--epochs", type=int, help="passes over the training split")
    parser.add_argument("--batch-size", type=int, help="examples per step (over all processes)")
    parser.add_argument("--lr", type=float, help="Adam learning rate")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    parser.add_argument("--time-budget-s", type=float, help="stop (validate, checkpoint) after this many seconds")
    parser.add_argument("--device", help='"auto", "cpu", "cuda" or "cuda:N"')
    add_precision_flag(parser, default=None)  # applied only when given, like every flag here
    parser.add_argument("--seed", type=int, help="seed of the weights, data order and augmentations")
    parser.add_argument("--num-frames", type=int, help="frames per example (data and model)")
    parser.add_argument("--height", type=int, help="frame height of the prepared data")
    parser.add_argument("--width", type=int, help="frame width of the prepared data")
    parser.add_argument("--num-workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--width-mult", type=float, help="channel-width multiplier of the depth network (the pose network has --set model.pose_width)")
    parser.add_argument("--icp-weight", type=float, help="weight of the 3D loss (0 turns it off)")
    parser.add_argument("--icp-metric", choices=ICP_METRICS, help="residual of the 3D loss")
    parser.add_argument("--icp-correspondence", choices=ICP_CORRESPONDENCES, help="how the 3D loss pairs points")
    parser.add_argument("--icp-iterations", type=int, help="ICP iterations per 3D-loss evaluation")
    parser.add_argument("--use-ssim", action=argparse.BooleanOptionalAction, default=None, help="the SSIM term")
    parser.add_argument(
        "--use-principled-masks", action=argparse.BooleanOptionalAction, default=None, help="the validity masks"
    )
    parser.add_argument("--augment", action=argparse.BooleanOptionalAction, default=None, help="training augmentations")
    parser.add_argument(
        "--deterministic",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="deterministic kernels (a resumed run then matches an uninterrupted one bit for bit)",
    )
    parser.add_argument(
        "--learn-intrinsics",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="learn the camera's focal length and principal point with the networks (needs rotation in the "
        "video; required for data prepared with --unknown-intrinsics). One camera for the training video, "
        "square pixels, motions relative to the focal length; Gordon et al.'s way: also --set "
        "model.intrinsics_head=features --set model.focal_relative_motion=false --set model.square_pixels=false",
    )
    recipe = parser.add_mutually_exclusive_group()
    recipe.add_argument(
        "--hand-held",
        action="store_true",
        help="the recipe for a hand-held (shaky, rotation-dominated) video, applied before the other flags and "
        f"--set: {' '.join('--set ' + item for item in HAND_HELD)} (docs/findings.md, 'Hand-held video'; not in the paper)",
    )
    recipe.add_argument(
        "--vehicle",
        action="store_true",
        help="the recipe for a camera on a car (it drives along arcs at a steady speed and cannot slide "
        "sideways; its body may pitch a little on its suspension, and its camera sit pitched on it), with monodepth2's "
        "SSIM-heavy photometric weights and a weaker smoothness, applied before the other flags and --set: "
        f"{' '.join('--set ' + item for item in VEHICLE)}, and {' '.join('--set ' + item for item in VEHICLE_LEARNED_CAMERA)} "
        "where the camera is learned (docs/findings.md, 'Ego-motion on smooth drives'; not in the paper)",
    )
    _show_config_defaults(parser)
    parser.set_defaults(func=run)


def _show_config_defaults(parser: argparse.ArgumentParser) -> None:
    """Append to each convenience flag's help the config field it sets and that field's default."""
    defaults = Config().to_dict()
    for action in parser._actions:
        if action.dest not in FLAG_FIELDS:
            continue
        field = _fields(action.dest)[0]
        group, name = field.split(".")
        where = "the data's manifest.json, else " if action.dest in MANIFEST_FLAGS else ""
        action.help = f"{action.help} (default: {where}{field} = {defaults[group][name]})"


def _fields(flag: str) -> tuple[str, ...]:
    names = FLAG_FIELDS[flag]
    return (names,) if isinstance(names, str) else names


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _given_fields(args: argparse.Namespace) -> set[str]:
    """Dotted config fields the user set: by a flag, by `--set`, or in the `--config` file."""
    given = {item.partition("=")[0].strip() for item in args.overrides}
    for flag in FLAG_FIELDS:
        if getattr(args, flag) is not None:
            given.update(_fields(flag))
    if args.config is not None and Path(args.config).is_file():
        try:
            tree = yaml.safe_load(Path(args.config).read_text())
        except yaml.YAMLError:
            tree = None  # load_config reports it, naming the file
        if isinstance(tree, dict):
            given.update(f"{g}.{f}" for g, fields in tree.items() if isinstance(fields, dict) for f in fields)
    return given


def _manifest_shape(root: Path) -> dict[str, int] | None:
    """`{"num_frames", "height", "width"}` from a dataset's manifest.json (`prepare`'s or `synth`'s),
    or None for data without one (prepared by the original release's tools)."""
    from vid2depth.data.format import read_manifest

    try:
        manifest = read_manifest(root)
    except ValueError:
        return None
    if not isinstance(manifest, dict):
        return None
    if isinstance(manifest.get("synthetic"), dict):
        settings, frames = manifest["synthetic"], manifest.get("frames_per_example")
    elif isinstance(manifest.get("settings"), dict):
        settings, frames = manifest["settings"], manifest["settings"].get("seq_length")
    else:
        return None
    shape = {"num_frames": frames, "height": settings.get("height"), "width": settings.get("width")}
    return shape if all(isinstance(v, int) for v in shape.values()) else None


def _with_flag_names(error: ValueError, args: argparse.Namespace) -> ValueError:
    """The error with each config field the user set by a flag named by that flag too."""
    text = str(error)
    for flag in FLAG_FIELDS:
        if getattr(args, flag) is None:
            continue
        for name in _fields(flag):
            text = re.sub(rf"(?<![\w.]){re.escape(name)}(?![\w])", f"{_flag(flag)} ({name})", text)
    return ValueError(text)


def build_config(args: argparse.Namespace) -> Config:
    """The run's config from the command line (see the module docstring for the order)."""
    base = None
    if args.resume:
        saved = args.out / "config.yaml"
        if not saved.is_file():
            raise FileNotFoundError(f"{saved}: nothing to resume (no config.yaml in the run folder)")
        base = load_config(saved)
    overrides = []
    if args.data:
        # A JSON list is a YAML list whatever characters the paths hold.
        overrides.append(f"data.roots={json.dumps([str(path.resolve()) for path in args.data])}")
    if args.init_from is not None:
        overrides.append(f"train.init_from={args.init_from.resolve()}")
    # The first folder's manifest gives the frame size; the others must match it (MixedDataset).
    shape = None if not args.data or args.resume else _manifest_shape(args.data[0])
    if shape is not None:
        given = _given_fields(args)
        for flag in MANIFEST_FLAGS:
            names = _fields(flag)
            if not given.intersection(names):
                overrides += [f"{name}={shape[flag]}" for name in names]
    if getattr(args, "hand_held", False):
        overrides += list(HAND_HELD)
    if getattr(args, "vehicle", False):
        overrides += list(VEHICLE)
    for flag in FLAG_FIELDS:
        value = getattr(args, flag)
        if value is not None:
            overrides += [f"{name}={value}" for name in _fields(flag)]
    try:
        config = load_config(args.config, [*overrides, *args.overrides], base=base)
        if getattr(args, "vehicle", False) and config.model.learn_intrinsics:
            # A learned camera (by a flag, --set or --config): the recipe without its mount, before --set.
            config = load_config(args.config, [*overrides, *VEHICLE_LEARNED_CAMERA, *args.overrides], base=base)
    except ValueError as error:
        raise _with_flag_names(error, args) from None
    if not config.data.roots:
        raise ValueError("no data folder: pass --data DIR")
    if shape is not None:
        have = {"num_frames": config.data.num_frames, "height": config.data.height, "width": config.data.width}
        wrong = [f"{_flag(k)} {have[k]}" for k in MANIFEST_FLAGS if have[k] != shape[k]]
        if wrong:
            raise ValueError(
                f"{', '.join(wrong)} does not match the data: {args.data[0] / 'manifest.json'} says "
                f"{shape['height']}x{shape['width']} frames, {shape['num_frames']} per example "
                f"(leave these out to use the data's)"
            )
    return config


def run(args: argparse.Namespace) -> int:
    # Imported here: the trainer pulls in torch and TensorBoard, which `vid2depth --help` and
    # the other commands should not pay for.
    from vid2depth.training.distributed import env_dist_info
    from vid2depth.training.trainer import TrainingDiverged, train

    from vid2depth.fileio import check_writable

    if args.out is None and not args.print_config:
        raise ValueError("--out RUN_FOLDER is required (unless --print-config)")
    if args.resume and args.out is None:
        raise ValueError("--resume needs --out RUN_FOLDER")
    config = build_config(args)
    if args.print_config:
        print(config_to_yaml(config), end="")
        return 0
    check_writable(args.out, "--out")
    try:
        result = train(config, args.out, resume=args.resume)
    except TrainingDiverged as error:
        print(f"vid2depth train: {error}", file=sys.stderr)
        return EXIT_DIVERGED
    if not env_dist_info().is_main:
        return 0  # under torchrun, rank 0 speaks for the run
    if result.stop_reason == "sigterm":
        print(
            f"vid2depth train: SIGTERM received at step {result.step}; checkpoint written to "
            f"{result.last_checkpoint}; continue with --resume",
            file=sys.stderr,
        )
    else:
        best = f"; best {result.best_metric} {result.best_value:.4g} in {result.best_checkpoint}" if result.best_checkpoint else ""
        print(f"vid2depth train: {result.stop_reason} at step {result.step}; last checkpoint {result.last_checkpoint}{best}")
    if result.collapse_warning is not None:
        print(f"vid2depth train: {result.collapse_warning}")
    return 0
