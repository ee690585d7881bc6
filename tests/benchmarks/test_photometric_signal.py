"""benchmarks/photometric_signal.py: its two errors on hand-made sequences, and the script on a
tiny world (two frames at 32x96, two variants, the demo's street)."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from bench_module import load_benchmark



@pytest.fixture(scope="module")
def signal() -> ModuleType:
    return load_benchmark("photometric_signal")


K = np.array([[100.0, 0.0, 6.0], [0.0, 100.0, 4.0], [0.0, 0.0, 1.0]])


def test_a_camera_that_does_not_move_leaves_the_whole_change_unexplained(signal: ModuleType):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 8, 12, 3), dtype=np.uint8)
    result = signal.photometric_signal(frames, np.full((2, 8, 12), 10.0), np.repeat(np.eye(4)[None], 2, 0), K)
    assert result["no_motion"] > 0.1 and result["true_warp"] == pytest.approx(result["no_motion"])
    assert result["ratio"] == pytest.approx(1.0)


def test_a_sideways_step_that_moves_the_image_one_pixel_is_explained_exactly(signal: ModuleType):
    """The camera steps 0.1 m right at 10 m depth with fx = 100: a point at column u of frame 1 is
    at column u + 1 of frame 0, so frame 1 is frame 0 shifted left by one pixel."""
    rng = np.random.default_rng(1)
    first = rng.integers(0, 256, (8, 12, 3), dtype=np.uint8)
    second = np.roll(first, -1, axis=1)  # its last column is frame 0's first: outside the warp
    poses = np.repeat(np.eye(4)[None], 2, 0)
    poses[1, 0, 3] = 0.1
    result = signal.photometric_signal(np.stack([first, second]), np.full((2, 8, 12), 10.0), poses, K)
    assert result["true_warp"] == pytest.approx(0.0, abs=1e-5) and result["no_motion"] > 0.1
    assert result["ratio"] == pytest.approx(0.0, abs=1e-4)


def test_the_script_on_a_tiny_world(signal: ModuleType, tmp_path: Path):
    assert all("," not in name for name in signal.VARIANTS)  # --variants is comma-separated
    out = tmp_path / "signal"
    rows = signal.main(["--out", str(out), "--worlds", "1", "--variants", "as rendered,clean imaging",
                        "--frames", "2", "--height", "32", "--width", "96"])
    assert [(r["world"], r["variant"]) for r in rows] == [
        ("family 1", "as rendered"), ("family 1", "clean imaging"), ("demo street/drive", "as rendered")]
    assert all(0 < r["true_warp"] and 0 < r["ratio"] < 1.5 for r in rows)
    assert json.loads(out.with_suffix(".json").read_text()) == rows
    text = out.with_suffix(".md").read_text()
    assert "| family 1 | clean imaging |" in text and f"| {rows[-1]['ratio']:.2f} |" in text
    with pytest.raises(SystemExit):
        signal.main(["--out", str(out), "--variants", "no such"])
