"""Benchmark the synthetic renderer: frames per second at the training size.

    python benchmarks/bench_render.py [--frames 40] [--height 128] [--width 416] [--workers 2]

Renders sequences of the two scene kinds (street/drive, park/handheld) with the renderer's
anti-aliasing on (adaptive 5-sample quincunx supersampling, exact centre-ray depth), first in one
process, then one sequence per worker process in parallel (the way `vid2depth synth --workers N`
renders scenes). Times include scene generation and 8-bit quantisation, not file writing.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor

from vid2depth.data.synthetic import SynthSettings, render_sequence

CASES = (("street", "drive"), ("park", "handheld"))


def _render(args: tuple[str, str, int, int, int, int]) -> float:
    kind, motion, height, width, frames, seed = args
    start = time.process_time()
    render_sequence(SynthSettings(kind=kind, motion=motion, height=height, width=width), frames, seed=seed)
    return time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40, help="frames per sequence")
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=416)
    parser.add_argument("--workers", type=int, default=2, help="parallel processes for the throughput run")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} "
          f"(other processes share these cores)")
    _render(("street", "drive", args.height, args.width, 2, 0))  # warm up imports and caches
    for kind, motion in CASES:
        start = time.perf_counter()
        cpu = _render((kind, motion, args.height, args.width, args.frames, 1))
        wall = time.perf_counter() - start
        print(f"{kind}/{motion} {args.height}x{args.width}, 1 process: {1000 * wall / args.frames:.1f} ms/frame "
              f"wall, {1000 * cpu / args.frames:.1f} ms/frame CPU -> {args.frames / wall:.1f} frames/s")
    jobs = [(kind, motion, args.height, args.width, args.frames, 10 + w)
            for w in range(args.workers) for kind, motion in CASES[w % 2:w % 2 + 1]]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        list(pool.map(_render, [(k, m, args.height, args.width, 2, 0) for k, m, *_ in jobs]))  # warm up
        start = time.perf_counter()
        list(pool.map(_render, jobs))
        wall = time.perf_counter() - start
    total = args.frames * len(jobs)
    print(f"mixed street/park {args.height}x{args.width}, {args.workers} processes: {total} frames in {wall:.2f} s "
          f"-> {total / wall:.1f} frames/s")


if __name__ == "__main__":
    main()
