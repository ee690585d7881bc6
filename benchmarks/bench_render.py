"""Frames per second of the synthetic renderer at the training size, 128x416.

Renders sequences of the two scene kinds (street/drive, park/handheld) with anti-aliasing on
(adaptive 5-sample quincunx supersampling; depth from the exact centre ray), first in one process,
then one sequence per worker process in parallel, the way `vid2depth synth --workers 2` renders
scenes. Times include scene generation and 8-bit quantisation, not file writing. CPU time per
frame is reported too: unlike the wall-clock rates it does not depend much on what else the
machine is running.

    python benchmarks/bench_render.py [--frames 40]        (or `make bench`, which runs every benchmark)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

from vid2depth.data.synthetic import SynthSettings, render_sequence

HEIGHT, WIDTH, FRAMES, WORKERS = 128, 416, 40, 2
CASES = (("street", "drive"), ("park", "handheld"))


def _render(job: tuple[str, str, int, int]) -> tuple[float, float]:
    """Render one sequence; (wall seconds, CPU seconds)."""
    kind, motion, frames, seed = job
    start, cpu = time.perf_counter(), time.process_time()
    render_sequence(SynthSettings(kind=kind, motion=motion, height=HEIGHT, width=WIDTH), frames, seed=seed)
    return time.perf_counter() - start, time.process_time() - cpu


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=FRAMES, help=f"frames per timed sequence (default {FRAMES})")
    return parser.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    frames = _parse(argv or []).frames
    rows: list[dict] = []
    _render(("street", "drive", 2, 0))  # imports and first-call costs out of the timings
    for kind, motion in CASES:
        wall, cpu = _render((kind, motion, frames, 1))
        notes = f"{kind}/{motion}, {frames} frames, 1 process, {1000 * cpu / frames:.0f} ms CPU per frame"
        rows.append({"benchmark": "synth_render", "metric": f"frames/s, 1 process ({kind})",
                     "value": frames / wall, "unit": "frames/s", "notes": notes})
    jobs = [(*CASES[w % len(CASES)], frames, 10 + w) for w in range(WORKERS)]
    with ProcessPoolExecutor(max_workers=WORKERS) as pool:
        list(pool.map(_render, [(kind, motion, 2, 0) for kind, motion, *_ in jobs]))  # warm up the workers
        start = time.perf_counter()
        list(pool.map(_render, jobs))
        wall = time.perf_counter() - start
    rows.append({"benchmark": "synth_render", "metric": f"frames/s, {WORKERS} processes (street + park)",
                 "value": frames * WORKERS / wall, "unit": "frames/s",
                 "notes": f"{HEIGHT}x{WIDTH}, {frames} frames per process, one sequence each; "
                          f"load average {os.getloadavg()[0]:.1f} (other processes share the cores)"})
    return rows


if __name__ == "__main__":
    for row in main(sys.argv[1:]):
        print(f"{row['metric']}: {row['value']:.1f} {row['unit']} ({row['notes']})")
