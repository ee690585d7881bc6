"""Training in each precision: what is recorded, and bf16 learning as well as fp32."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vid2depth import precision
from vid2depth.training.checkpoint import load_checkpoint
from vid2depth.training.trainer import train

from corridor_world import tiny_config, write_corridor_dataset


@pytest.mark.parametrize("fast, expected", [(True, "bf16"), (False, "fp32")])
def test_auto_resolves_and_is_recorded(corridor_root: Path, tmp_path: Path, monkeypatch, capsys, fast, expected) -> None:
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: fast)
    result = train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")
    assert f"precision: {expected} (train.precision=auto" in capsys.readouterr().out
    assert load_checkpoint(result.last_checkpoint)["precision"] == expected
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["precision"] for m in metrics] == [expected]


@pytest.mark.slow
def test_bf16_ends_as_close_to_ground_truth_as_fp32(tmp_path: Path) -> None:
    """Accuracy parity, short: the same seed and steps in fp32 and bf16 end within 5 % relative
    abs rel of each other (the README's parity figure, at the demo's setting, is the long form).

    At 80 steps the two runs are still chaotic (measured: 0.446 vs 0.534); at 150 both have
    settled (seeds 0 and 1: fp32 0.333, 0.332; bf16 0.344, 0.346)."""
    height, width = 24, 72
    root = write_corridor_dataset(tmp_path / "data", num_train=160, num_val=4, height=height, width=width)
    results = {}
    for name in ("fp32", "bf16"):
        config = tiny_config(
            root, f"data.height={height}", f"data.width={width}", "model.width=0.25", "loss.smoothness_weight=0",
            "train.batch_size=4", "train.lr=1e-3", "train.max_steps=150", "train.epochs=100", "train.log_every=50",
            "train.image_log_every=0", "train.checkpoint_every=1000", f"train.precision={name}",
        )
        result = train(config, tmp_path / name)
        assert load_checkpoint(result.last_checkpoint)["precision"] == name
        results[name] = result.val_metrics["abs_rel"]
    fp32, bf16 = results["fp32"], results["bf16"]
    assert fp32 != bf16  # the two runs really computed differently
    assert abs(bf16 - fp32) <= 0.05 * fp32, results
