"""`vid2depth train`: learn depth and ego-motion from a prepared data folder.

The config is built once, in this order: defaults (or, with `--resume`, the run's own
config.yaml), then `--config FILE.yaml`, then the convenience flags, then `--set a.b=c` items.

Exit codes: 0 when training finished, reached its step or time budget, or stopped on SIGTERM
after writing a checkpoint (resume it with `--resume`); 2 for bad input (config, data, run
folder); 3 when training stopped after too many non-finite steps in a row.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vid2depth.config import ICP_CORRESPONDENCES, ICP_METRICS, Config, load_config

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
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train the depth and ego-motion networks",
        description="Train on a prepared data folder (train.txt, val.txt, examples) and write a run folder: "
        "config.yaml, checkpoints/{last,best}.pt, tensorboard/, metrics.jsonl, train_log.jsonl.",
    )
    parser.add_argument("--data", type=Path, help="prepared data folder (required unless --resume)")
    parser.add_argument("--out", type=Path, required=True, help="run folder to write (or to resume)")
    parser.add_argument("--config", type=Path, help="YAML file with config groups data/model/loss/train")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="GROUP.FIELD=VALUE",
        help="override one config field, e.g. --set train.lr=1e-4 (repeatable)",
    )
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--max-steps", type=int)
    parser.add_argument("--time-budget-s", type=float, help="stop (validate, checkpoint) after this many seconds")
    parser.add_argument("--device", help='"auto", "cpu", "cuda" or "cuda:N"')
    parser.add_argument("--seed", type=int)
    parser.add_argument("--num-frames", type=int, help="frames per example (data and model)")
    parser.add_argument("--height", type=int, help="frame height of the prepared data")
    parser.add_argument("--width", type=int, help="frame width of the prepared data")
    parser.add_argument("--num-workers", type=int, help="DataLoader worker processes")
    parser.add_argument("--width-mult", type=float, help="channel-width multiplier of both networks")
    parser.add_argument("--icp-weight", type=float, help="weight of the 3D loss (0 turns it off)")
    parser.add_argument("--icp-metric", choices=ICP_METRICS)
    parser.add_argument("--icp-correspondence", choices=ICP_CORRESPONDENCES)
    parser.add_argument("--icp-iterations", type=int)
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
    parser.set_defaults(func=run)


def build_config(args: argparse.Namespace) -> Config:
    """The run's config from the command line (see the module docstring for the order)."""
    base = None
    if args.resume:
        saved = args.out / "config.yaml"
        if not saved.is_file():
            raise FileNotFoundError(f"{saved}: nothing to resume (no config.yaml in the run folder)")
        base = load_config(saved)
    overrides = [] if args.data is None else [f"data.root={args.data.resolve()}"]
    for flag, names in FLAG_FIELDS.items():
        value = getattr(args, flag)
        if value is not None:
            overrides += [f"{name}={value}" for name in ((names,) if isinstance(names, str) else names)]
    config = load_config(args.config, [*overrides, *args.overrides], base=base)
    if not config.data.root:
        raise ValueError("no data folder: pass --data DIR")
    return config


def run(args: argparse.Namespace) -> int:
    # Imported here: the trainer pulls in torch and TensorBoard, which `vid2depth --help` and
    # the other commands should not pay for.
    from vid2depth.training.distributed import env_dist_info
    from vid2depth.training.trainer import TrainingDiverged, train

    config = build_config(args)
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
    return 0
