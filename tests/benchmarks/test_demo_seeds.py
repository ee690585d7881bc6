"""benchmarks/demo_seeds.py: the demo over several seeds, its table and its resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from bench_module import load_benchmark

TINY = ["--steps", "1", "--budget", "600", "--scenes", "1", "--frames", "8", "--height", "32", "--width", "96",
        "--width-mult", "0.125", "--workers", "1", "--device", "cpu"]  # fmt: skip


demo_seeds = load_benchmark("demo_seeds")


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _row(seed, abs_rel, a1, ate, ratio):
    return {"seed": seed, "abs_rel": abs_rel, "a1": a1, "ate": ate, "ate_ratio": ratio}


def test_summary_of_hand_made_seeds():
    rows = [_row(0, 0.30, 0.5, 0.004, 0.5), _row(1, 0.36, 0.4, 0.006, 0.75), _row(2, 0.33, 0.6, 0.005, 0.625)]
    summary = demo_seeds.summarize(rows)
    assert summary["abs_rel"] == pytest.approx({"mean": 0.33, "min": 0.30, "max": 0.36})
    assert summary["a1"] == pytest.approx({"mean": 0.5, "min": 0.4, "max": 0.6})
    assert summary["ate_ratio"] == pytest.approx({"mean": 0.625, "min": 0.5, "max": 0.75})
    with pytest.raises(ValueError, match="no seeds"):
        demo_seeds.summarize([])


def test_two_seeds_end_to_end_and_the_resume(tmp_path: Path, monkeypatch):
    result = demo_seeds.main(["--out", str(tmp_path), "--seeds", "0,1", *TINY])
    rows = result["seeds"]
    assert [r["seed"] for r in rows] == [0, 1] and all(r["steps"] == 1 and r["cut_short"] is None for r in rows)
    for r in rows:
        metrics = json.loads((tmp_path / f"seed_{r['seed']}" / "report" / "metrics.json").read_text())
        ate = metrics["experiments"]["All losses"]["pose"]["ate_sfmlearner"]["mean"]
        assert r["ate_ratio"] == pytest.approx(ate / metrics["baseline"]["pose"]["ate_sfmlearner"]["mean"])
        assert r["abs_rel"] == metrics["experiments"]["All losses"]["depth"]["caps"]["80"]["abs_rel"]
    table = (tmp_path / "demo_seeds.md").read_text()
    assert "| mean [range] |" in table and table.count("\n| 0 |") + table.count("\n| 1 |") == 2
    assert json.loads((tmp_path / "demo_seeds.json").read_text())["summary"] == result["summary"]
    # A second call reads the finished seeds back and trains nothing.
    monkeypatch.setattr(demo_seeds, "vid2depth", lambda argv: pytest.fail(f"ran {argv}"))
    assert demo_seeds.main(["--out", str(tmp_path), "--seeds", "1,0", *TINY])["summary"] == result["summary"]
    # Other demo flags on the same folder would mix two settings in one table: refused.
    with pytest.raises(SystemExit, match="with the flags"):
        demo_seeds.main(["--out", str(tmp_path), "--seeds", "0", *TINY[:-2], "--device", "auto"])


def test_the_seeds_and_the_folder_are_its_own(tmp_path: Path):
    with pytest.raises(SystemExit):
        demo_seeds.main(["--out", str(tmp_path), "--seed", "3"])
    with pytest.raises(SystemExit):
        demo_seeds.main(["--out", str(tmp_path), "--seeds", "a,b"])
