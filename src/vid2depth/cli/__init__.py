"""The `vid2depth` command line: a thin layer over typed functions.

Each subcommand lives in its own module under `vid2depth.cli` and exposes
`register(subparsers)`, which adds its parser and sets `func(args) -> int` as the default.
A command is listed here only once it exists.
"""

from __future__ import annotations

import argparse
import importlib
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
    "vid2depth.cli.export",
    "vid2depth.cli.demo",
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
    except (ValueError, FileNotFoundError) as error:
        # Bad input from the user: one clear line naming what is wrong, no traceback.
        print(f"vid2depth {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vid2depth {args.command}: interrupted", file=sys.stderr)
        return 130
