"""`python -m vid2depth` runs the command-line interface."""

from vid2depth.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
