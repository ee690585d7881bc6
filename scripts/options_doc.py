"""Write docs/options.md, every configuration field with one line each, from `vid2depth.config`.

    python scripts/options_doc.py [--out docs/options.md] [--check]

The table is `vid2depth.config.options_markdown()`: each field's type, default and docstring, the
named recipes and the removed options. `--check` writes nothing and exits 1 when the file is stale
(tests/test_config.py checks the same).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vid2depth.config import options_markdown

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "docs" / "options.md"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"file to write (default: {DEFAULT_OUT})")
    parser.add_argument("--check", action="store_true", help="only compare: exit 1 when the file is stale")
    args = parser.parse_args(argv)
    text = options_markdown()
    if args.check:
        stale = not args.out.is_file() or args.out.read_text() != text
        print(f"{args.out}: {'stale, run python scripts/options_doc.py' if stale else 'up to date'}")
        return 1 if stale else 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
