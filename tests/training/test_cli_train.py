"""`vid2depth train` end to end on the tiny corridor, in a temporary folder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

import vid2depth.training.trainer as trainer_module
from vid2depth.cli import build_parser, main
from vid2depth.cli.train import build_config
from vid2depth.config import load_config
from vid2depth.training.checkpoint import load_checkpoint

from corridor_world import HEIGHT, WIDTH, write_corridor_dataset

TINY = [
    "--height", str(HEIGHT),
    "--width", str(WIDTH),
    "--width-mult", "0.125",
    "--icp-weight", "0",
    "--batch-size", "2",
    "--num-workers", "0",
    "--device", "cpu",
    "--epochs", "1",
]  # fmt: skip


def test_train_then_resume(corridor_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = tmp_path / "run"
    assert main(["train", "--data", str(corridor_root), "--out", str(run), *TINY, "--max-steps", "2"]) == 0
    out = capsys.readouterr().out
    assert "max_steps at step 2" in out and "best abs_rel" in out
    assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == 2
    # The run's own config is the base of a resume: no --data or model flags needed.
    # The saved max_steps=2 holds until overridden.
    assert main(["train", "--out", str(run), "--resume", "--set", "train.max_steps=null"]) == 0
    assert "finished at step 4" in capsys.readouterr().out
    config = load_config(run / "config.yaml")
    assert config.model.width == 0.125 and config.data.roots == (str(corridor_root.resolve()),)


def test_flags_config_file_and_set(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 0.001\n  seed: 5\nloss:\n  use_ssim: false\n")
    args = build_parser().parse_args(
        [
            "train", "--data", "d", "--out", "r", "--config", str(path),
            "--seed", "6", "--no-use-principled-masks", "--icp-metric", "point_to_point",
            "--width-mult", "0.5", "--set", "train.seed=7", "--set", "train.grad_clip_norm=10",
        ]
    )  # fmt: skip
    config = build_config(args)
    assert config.train.lr == 0.001  # from the file
    assert config.loss.use_ssim is False  # from the file
    assert config.train.seed == 7  # --set wins over the flag, which wins over the file
    assert config.loss.use_principled_masks is False
    assert config.loss.icp_metric == "point_to_point"
    assert config.model.width == 0.5 and config.train.grad_clip_norm == 10.0
    assert config.data.roots == (str(Path("d").resolve()),)
    five = build_config(build_parser().parse_args(["train", "--data", "d", "--out", "r", "--num-frames", "5"]))
    assert five.data.num_frames == five.model.num_frames == 5
    assert five.train.precision == "auto"  # the default where --precision is not given
    bf16 = build_config(build_parser().parse_args(["train", "--data", "d", "--out", "r", "--precision", "bf16"]))
    assert bf16.train.precision == "bf16"



def test_hand_held_sets_its_recipe_under_the_other_flags(tmp_path: Path) -> None:
    def config(*argv: str):
        return build_config(build_parser().parse_args(["train", "--data", "d", "--out", "r", *argv]))

    plain, held = config(), config("--hand-held")
    assert (plain.model.pose_input, plain.loss.rotation_consistency_weight, plain.loss.refine_motion) == ("stack", 0.0, 0)
    assert (held.model.pose_input, held.loss.rotation_consistency_weight, held.loss.refine_motion) == (
        "refined_affine_flow", 1.0, 3)
    # Nothing else changes, and --set and a config file's fields give way to the recipe only
    # where the file comes first: the file, then the recipe, then --set.
    for group in ("data", "train"):
        assert getattr(held, group) == getattr(plain, group)
    path = tmp_path / "c.yaml"
    path.write_text("loss:\n  refine_motion: 5\n  ssim_weight: 0.5\n")
    mixed = config("--config", str(path), "--hand-held", "--set", "loss.rotation_consistency_weight=0.5")
    assert mixed.loss.refine_motion == 3 and mixed.loss.ssim_weight == 0.5
    assert mixed.loss.rotation_consistency_weight == 0.5

def test_vehicle_sets_its_recipe_and_excludes_hand_held(capsys) -> None:
    def config(*argv: str):
        return build_config(build_parser().parse_args(["train", "--data", "d", "--out", "r", *argv]))

    plain, car = config(), config("--vehicle")
    assert (car.model.motion_model, car.model.pose_input, car.model.constant_speed, car.model.travel_offset,
            car.model.learn_mount, car.model.mount_axes, car.loss.rotation_consistency_weight,
            car.train.ema_decay) == ("vehicle", "affine_flow", True, "vertical", True, "vertical", 1.0, 0.99)
    assert plain.model.motion_model == "free" and plain.train.ema_decay is None and not plain.model.learn_mount
    assert car.data == plain.data
    assert dataclasses.replace(car.train, ema_decay=None) == plain.train
    # A learned camera, by the flag or by --set: the recipe without its mount; --set still wins.
    for learned in (config("--vehicle", "--learn-intrinsics"), config("--vehicle", "--set", "model.learn_intrinsics=true")):
        assert learned.model.learn_intrinsics and not learned.model.learn_mount and learned.model.constant_speed
    assert config("--vehicle", "--learn-intrinsics", "--set", "model.learn_mount=true").model.learn_mount
    assert not config("--learn-intrinsics").model.learn_mount
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--data", "d", "--out", "r", "--vehicle", "--hand-held"])
    assert "not allowed with argument" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--max-steps", "1"], "no data folder: pass --data DIR"),
        (["--data", "{tmp}/nowhere", "--max-steps", "1"], "nowhere: data folder not found"),
        (["--data", "{tmp}", "--set", "train.lr=-1"], "train.lr must be > 0"),
        (["--data", "{tmp}", "--config", "{tmp}/missing.yaml"], "missing.yaml: config file not found"),
        (["--resume", "--data", "{tmp}"], "nothing to resume"),
        # Removed options name themselves.
        (["--data", "{tmp}", "--set", "train.pose_warmup_steps=200"], "train.pose_warmup_steps was removed"),
        (["--data", "{tmp}", "--set", "model.pose_input=normal_flow"], "model.pose_input=normal_flow was removed"),
    ],
)
def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture, argv: list[str], message: str) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(["train", "--out", str(tmp_path / "run"), *TINY, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bad_data_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = write_corridor_dataset(tmp_path / "data", num_train=4, num_val=1)
    (root / "corridor" / "000001_cam.txt").write_text("1,2,3\n")
    argv = ["train", "--data", str(root), "--out", str(tmp_path / "run"), *TINY, "--num-workers", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("vid2depth train: error: ") and "000001_cam.txt: expected 9 numbers" in err[-1]


def test_diverged_exit_code(corridor_root: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    original = trainer_module.compute_losses

    def nan_losses(*args):
        loss, terms, visuals = original(*args)
        return loss * float("nan"), terms, visuals

    monkeypatch.setattr(trainer_module, "compute_losses", nan_losses)
    argv = ["train", "--data", str(corridor_root), "--out", str(tmp_path / "run"), *TINY, "--epochs", "2"]
    assert main(argv) == 3
    assert "5 steps in a row had a non-finite loss" in capsys.readouterr().err


def test_final_message_reports_a_collapse(corridor_root: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    from test_trainer import flat_depth_models

    monkeypatch.setattr(trainer_module, "build_models", flat_depth_models)
    argv = ["train", "--data", str(corridor_root), "--out", str(tmp_path / "run"), *TINY,
            "--set", "train.collapse_check_from=0"]
    assert main(argv) == 0
    last_lines = capsys.readouterr().out.splitlines()[-2:]
    assert last_lines[0].startswith("vid2depth train: finished at step 4")
    assert last_lines[1].startswith("vid2depth train: warning: the depth network has collapsed")


@pytest.mark.parametrize("device", ["auto", "cuda:0"])
def test_deterministic_on_cuda_is_refused(
    corridor_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch, device: str
) -> None:
    # A machine with one GPU, faked: the refusal comes before anything touches the device.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    run = tmp_path / "run"
    argv = ["train", "--data", str(corridor_root), "--out", str(run), *TINY, "--device", device]
    assert main([*argv, "--set", "train.deterministic=true"]) == 2
    err = capsys.readouterr().err.strip()
    assert "train.deterministic needs train.device=cpu" in err and "CPU guarantee" in err
    assert len(err.splitlines()) == 1 and not run.exists()
