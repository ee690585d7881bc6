"""The `vid2depth` command line: a thin layer over typed functions.

Each subcommand lives in its own module under `vid2depth.cli` and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int` as the default.
A command is listed here only once it exists.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Sequence

from vid2depth import __version__

# One line per subcommand module; each module registers one top-level command.
COMMAND_MODULES: tuple[str, ...] = (
    "vid2depth.cli.synth",
    "vid2depth.cli.prepare",
    "vid2depth.cli.train",
    "vid2depth.cli.evaluate",
    "vid2depth.cli.infer",
    "vid2depth.cli.fit",
    "vid2depth.cli.export",
    "vid2depth.cli.intrinsics",
    "vid2depth.cli.demo",
)


def add_precision_flag(parser: argparse.ArgumentParser, default: str | None = "auto") -> None:
    """`--precision auto|fp32|bf16`, the same on every command that runs the networks."""
    from vid2depth.config import PRECISIONS

    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help="precision of the networks: auto (the default: bf16 where the hardware runs it natively, else "
        "fp32), fp32 or bf16",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vid2depth",
        description="Learn depth and ego-motion from monocular video without ground truth.",
    )
    parser.add_argument("--version", action="version", version=f"vid2depth {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as error:
        # Bad input, or an output that cannot be written (permissions, read-only, disk full):
        # one clear line naming what is wrong, no traceback.
        print(f"vid2depth {args.command}: error: {error_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        detail = f" ({stop})" if str(stop) else ""
        print(f"vid2depth {args.command}: interrupted{detail}", file=sys.stderr)
        return 130


def error_line(error: BaseException) -> str:
    """One line for an error: an OSError as `PATH: reason` (without Python's `[Errno N]`)."""
    if isinstance(error, OSError) and error.strerror:
        where = f"{error.filename}: " if error.filename is not None else ""
        return f"{where}{error.strerror}"
    return " ".join(str(error).split()) or type(error).__name__


def intrinsics_arg(text: str) -> tuple[float, float, float, float]:
    """The `--intrinsics FX,FY,CX,CY` value of every command: four finite numbers, focal lengths > 0."""
    fields = text.replace(" ", "").split(",")
    try:
        values = tuple(float(x) for x in fields)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY numbers, got {text!r}") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected 4 numbers FX,FY,CX,CY, got {len(values)}")
    if not all(math.isfinite(v) for v in values) or values[0] <= 0 or values[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected finite numbers with FX, FY > 0, got {text!r}")
    return values


def warn_frame_size(height: int, width: int) -> None:
    """Warn, when writing data, that `train` with the default loss scales will refuse this size."""
    from vid2depth.config import LossConfig, frame_size_problem

    scales = LossConfig().num_scales
    problem = frame_size_problem(height, width, scales)
    if problem:
        print(f"vid2depth: warning: `train` with its default {scales} loss scales will refuse these frames: "
              f"{problem} (or train with a smaller --set loss.num_scales=N)", file=sys.stderr)
