"""Run every benchmark under benchmarks/ and write one table (`make bench`).

Each `bench_*.py` exposes `main() -> list[dict]`; every row has at least `benchmark`, `metric`,
`value` and `unit` and may add `notes`. The combined table goes to stdout and to
`benchmarks/results.md` (`--out`) with the machine it was measured on.

    python benchmarks/run_all.py [NAME ...] [--out benchmarks/results.md]

NAMEs pick the benchmarks whose file name contains one of them (default: all).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine_description() -> str:
    import torch

    from vid2depth.precision import cpu_description

    cpu = cpu_description()  # the model, its instruction set and whether it runs bf16 natively
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (
        f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads), {gpu}, Python {platform.python_version()}"
    )


def load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module
    spec.loader.exec_module(module)
    return module


def format_table(rows: list[dict]) -> str:
    lines = ["| benchmark | metric | value | unit | notes |", "|---|---|---|---|---|"]
    for row in rows:
        value = row["value"]
        shown = f"{value:.4g}" if isinstance(value, float) else str(value)
        lines.append(f"| {row['benchmark']} | {row['metric']} | {shown} | {row['unit']} | {row.get('notes', '')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="run only the benchmarks whose file name contains one of these")
    parser.add_argument("--out", type=Path, default=HERE / "results.md",
                        help="where the table goes (default: benchmarks/results.md)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    paths = sorted(HERE.glob("bench_*.py"))
    if args.names:
        paths = [p for p in paths if any(n in p.stem for n in args.names)]
    import torch

    machine = machine_description()  # before any benchmark changes the thread count
    threads = torch.get_num_threads()
    rows: list[dict] = []
    for path in paths:
        print(f"== {path.stem}", flush=True)
        torch.set_num_threads(threads)  # each benchmark starts from the default
        start = time.perf_counter()
        rows.extend(load(path).main())
        print(f"   ({time.perf_counter() - start:.0f} s)", flush=True)
    stamp = datetime.date.today().isoformat()
    table = format_table(rows)
    text = f"Measured {stamp} on: {machine}\n\n{table}\n"
    args.out.write_text(text)
    print()
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
