"""Training in each precision: what is resolved and recorded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vid2depth import precision
from vid2depth.training.checkpoint import load_checkpoint
from vid2depth.training import trainer
from vid2depth.training.trainer import train

from corridor_world import tiny_config


@pytest.mark.parametrize("fast, expected", [(True, "bf16"), (False, "fp32")])
def test_auto_resolves_and_is_recorded(corridor_root: Path, tmp_path: Path, monkeypatch, capsys, fast, expected) -> None:
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: fast)
    result = train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")
    assert f"precision: {expected} (train.precision=auto" in capsys.readouterr().out
    assert load_checkpoint(result.last_checkpoint)["precision"] == expected
    metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["precision"] for m in metrics] == [expected]


def test_resolved_once_per_run(corridor_root: Path, tmp_path: Path, monkeypatch) -> None:
    # The run resolves the setting once and passes the result to every step and validation batch.
    calls = []

    def counted(*args, **kwargs):
        calls.append(args)
        return precision.resolve_precision(*args, **kwargs)

    monkeypatch.setattr(trainer, "resolve_precision", counted)
    train(tiny_config(corridor_root, "train.max_steps=3"), tmp_path / "run")
    assert len(calls) == 1
