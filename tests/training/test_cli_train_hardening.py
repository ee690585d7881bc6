"""`vid2depth train` fails in one line, before the work, and leaves nothing half-made (issue 14)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from vid2depth.cli import main
from vid2depth.data.format import read_split

from corridor_world import HEIGHT, WIDTH

SMALL = ["--width-mult", "0.125", "--icp-weight", "0", "--batch-size", "2", "--num-workers", "0",
         "--device", "cpu"]


def _one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line.startswith("vid2depth")]
    assert len(err) == 1, err
    return err[0]


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """A synthetic dataset of 32x64 frames: its manifest.json gives the size."""
    root = tmp_path_factory.mktemp("synth") / "data"
    assert main(["synth", "--out", str(root), "--scenes", "1", "--val-scenes", "1", "--test-scenes", "0",
                 "--frames", "5", "--height", "32", "--width", "64"]) == 0
    return root


def _copy(root: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(root, tmp_path / "data"))


def _corrupt(root: Path, split: str, index: int) -> Path:
    path = read_split(root, split)[index].image_path(root)
    path.write_bytes(path.read_bytes()[:100])
    return path


def test_frame_size_and_count_come_from_the_manifest(synth_root, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(synth_root), "--out", str(run), *SMALL, "--max-steps", "1"]) == 0
    config = yaml.safe_load((run / "config.yaml").read_text())
    assert (config["data"]["height"], config["data"]["width"], config["model"]["num_frames"]) == (32, 64, 3)
    capsys.readouterr()
    # A flag that contradicts the data is one line naming it.
    assert main(["train", "--data", str(synth_root), "--out", str(tmp_path / "r2"), *SMALL, "--height", "64"]) == 2
    line = _one_error_line(capsys)
    assert "--height 64 does not match the data" in line and "32x64" in line
    assert not (tmp_path / "r2").exists()


def test_data_without_manifest_keeps_the_defaults(synth_root, tmp_path, capsys):
    root = _copy(synth_root, tmp_path)
    (root / "manifest.json").unlink()  # as the original release's tools prepare data
    assert main(["train", "--data", str(root), "--print-config"]) == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert (config["data"]["height"], config["data"]["width"]) == (128, 416)


def test_print_config_prints_the_resolved_config_and_exits(synth_root, tmp_path, capsys):
    assert main(["train", "--data", str(synth_root), "--print-config", "--lr", "0.001",
                 "--set", "train.epochs=7"]) == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["train"]["lr"] == 0.001 and config["train"]["epochs"] == 7 and config["data"]["height"] == 32
    assert not any(tmp_path.iterdir())


def test_errors_name_the_flag(synth_root, tmp_path, capsys):
    assert main(["train", "--data", str(synth_root), "--out", str(tmp_path / "r"), "--width-mult", "0"]) == 2
    assert "--width-mult (model.width) must be > 0" in _one_error_line(capsys)


@pytest.mark.parametrize("split", ["val", "train"])
def test_corrupt_image_stops_in_one_line_and_leaves_no_run_folder(synth_root, tmp_path, capsys, split):
    """A corrupt validation image is found before training starts, not after the first epoch."""
    root = _copy(synth_root, tmp_path)
    bad = _corrupt(root, split, -1)
    run = tmp_path / "run"
    assert main(["train", "--data", str(root), "--out", str(run), *SMALL, "--epochs", "1"]) == 2
    assert str(bad) in _one_error_line(capsys)
    assert not run.exists()


def test_unwritable_run_folder_is_one_line(synth_root, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["train", "--data", str(synth_root), "--out", str(blocker / "run"), *SMALL]) == 2
    assert f"{blocker / 'run'}: --out cannot be made" in _one_error_line(capsys)


def test_short_runs_are_logged_and_the_budget_is_shown(synth_root, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(synth_root), "--out", str(run), *SMALL, "--max-steps", "3",
                 "--time-budget-s", "600", "--set", "train.log_every=10"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 3]
    run2 = tmp_path / "run2"
    capsys.readouterr()
    assert main(["train", "--data", str(synth_root), "--out", str(run2), *SMALL, "--time-budget-s", "0.5",
                 "--set", "train.log_every=1"]) == 0
    err = capsys.readouterr().err
    assert "budget 0.5 s" in err and "budget=" in err
    # No forecast of all the epochs' steps: the bar has no total.
    assert "/1000" not in err and "ETA" not in err


def test_checkpoint_stores_the_training_intrinsics(synth_root, tmp_path):
    import numpy as np

    from vid2depth.data.format import read_intrinsics
    from vid2depth.training.checkpoint import load_checkpoint

    run = tmp_path / "run"
    assert main(["train", "--data", str(synth_root), "--out", str(run), *SMALL, "--max-steps", "1"]) == 0
    stored = np.array(load_checkpoint(run / "checkpoints" / "last.pt")["train_intrinsics"])
    ref = read_split(synth_root, "train")[0]
    np.testing.assert_allclose(stored, read_intrinsics(ref.cam_path(synth_root)))
