"""Throughput of `vid2depth prepare video` on a 720x1280 video down to 128x416.

The benchmark writes a 10 s (`--seconds`), 30 fps, 720x1280 H.264 video of a panning synthetic scene with
PyAV (not timed), then times `prepare_video` into a fresh folder: every frame as the whole
frame, and the paper's bike setting (every 6th frame, three vertical crops). Reported: decoded
input frames per second and examples written per second. One video is one stream, so its frames
go through one process, whose threads share the cores: FFmpeg's frame threads decode while
PIL resizes and the writer encodes JPEGs. CPU time per decoded frame (all threads) is reported
too: unlike the wall-clock rates it does not depend on what else the machine is running.

    python benchmarks/bench_prepare.py [--seconds 10]        (or `make bench`)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np
from PIL import Image

from vid2depth.data.prepare import PrepareSettings
from vid2depth.data.video import camera_spec, prepare_video

HEIGHT, WIDTH, FPS, SECONDS = 720, 1280, 30, 10


def write_benchmark_video(path: Path, num_frames: int = FPS * SECONDS) -> Path:
    """A camera panning 6 pixels a frame across a smooth random texture, H.264 yuv420p."""
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 256, size=(HEIGHT // 16, (WIDTH + 6 * num_frames) // 16, 3), dtype=np.uint8)
    scene = np.asarray(Image.fromarray(coarse).resize((coarse.shape[1] * 16, HEIGHT), Image.Resampling.BILINEAR))
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.options = {"preset": "veryfast", "crf": "20"}
        for i in range(num_frames):
            frame = np.ascontiguousarray(scene[:, 6 * i : 6 * i + WIDTH])
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=SECONDS, help=f"length of the video (default {SECONDS})")
    return parser.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Run the benchmark; `argv` as on the command line (None: the defaults)."""
    length_s = _parse(argv or []).seconds
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        video = write_benchmark_video(Path(tmp) / "bench.mp4", round(FPS * length_s))
        settings = PrepareSettings(height=128, width=416, workers=2)
        for name, every, crops in (("every frame, whole frame", 1, "none"), ("every 6th, three crops", 6, "three")):
            out = Path(tmp) / f"out_{every}_{crops}"
            start, cpu_start = time.perf_counter(), time.process_time()
            result = prepare_video(video, out, settings, camera_spec(hfov_deg=50.9), every=every, crops=crops,
                                   static_threshold=0.01)
            seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
            counts = result.manifest["counts"]
            notes = (f"{name}: 720x1280 H.264, {counts['frames_decoded']} frames decoded, "
                     f"{counts['examples']} examples, {seconds:.1f} s, 2 workers")
            rows.append({"benchmark": "prepare_video", "metric": f"decoded frames/s ({name})",
                         "value": counts["frames_decoded"] / seconds, "unit": "frames/s", "notes": notes})
            rows.append({"benchmark": "prepare_video", "metric": f"examples/s ({name})",
                         "value": counts["examples"] / seconds, "unit": "examples/s", "notes": notes})
            rows.append({"benchmark": "prepare_video", "metric": f"CPU time per decoded frame ({name})",
                         "value": 1000 * cpu / counts["frames_decoded"], "unit": "ms", "notes": notes})
    return rows


if __name__ == "__main__":
    for row in main(sys.argv[1:]):
        print(f"{row['metric']}: {row['value']:.1f} {row['unit']}  ({row['notes']})")
