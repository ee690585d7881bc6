from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import vid2depth.training.trainer as trainer_module
from vid2depth.config import Config, TrainConfig, load_config
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import FormatError
from vid2depth.eval.metrics import average_metrics, compute_depth_metrics
from vid2depth.models import build_models
from vid2depth.training.checkpoint import load_checkpoint, load_models
from vid2depth.training.trainer import TrainingDiverged, train, train_step, validate

from corridor_world import HEIGHT, WIDTH, corridor_intrinsics, tiny_config, write_corridor_dataset

HERE = Path(__file__).resolve().parent


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def flat_depth_models(model_config) -> tuple[torch.nn.Module, torch.nn.Module]:
    """`build_models` with a depth network forced to one disparity everywhere (a collapse)."""
    depth_net, pose_net = build_models(model_config)
    forward = depth_net.forward
    depth_net.forward = lambda image: [0.0 * disp + 0.5 for disp in forward(image)]
    return depth_net, pose_net


class TestRun:
    def test_run_folder(self, corridor_root: Path, tmp_path: Path) -> None:
        config = tiny_config(corridor_root)
        result = train(config, tmp_path / "run")
        run = tmp_path / "run"
        # 8 examples, batch 2: one epoch is 4 steps.
        assert result.step == 4 and result.stop_reason == "finished"
        assert result.last_checkpoint == run / "checkpoints" / "last.pt"
        assert result.best_checkpoint == run / "checkpoints" / "best.pt"
        assert result.best_metric == "abs_rel"
        assert result.best_value == pytest.approx(result.val_metrics["abs_rel"])
        assert load_config(run / "config.yaml") == config
        metrics = read_jsonl(run / "metrics.jsonl")
        assert [m["step"] for m in metrics] == [4]
        assert {"loss", "loss/reconstruction", "abs_rel", "rmse", "a1"} <= set(metrics[0]["val"])
        log = read_jsonl(run / "train_log.jsonl")
        assert [r["step"] for r in log] == [1, 2, 3, 4]
        assert {"loss", "reconstruction", "ssim", "smoothness", "grad_norm", "examples_per_s"} <= set(log[0])
        state = load_checkpoint(result.last_checkpoint)
        assert state["step"] == 4 and Config.from_dict(state["config"]) == config
        depth_net, _, loaded = load_models(result.best_checkpoint, device="cpu")
        assert loaded == config and not depth_net.training

    def test_tensorboard_has_losses_and_images(self, corridor_root: Path, tmp_path: Path) -> None:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        train(tiny_config(corridor_root, "train.max_steps=2"), tmp_path / "run")
        events = EventAccumulator(str(tmp_path / "run" / "tensorboard"), size_guidance={"images": 0})
        events.Reload()
        scalars, images = set(events.Tags()["scalars"]), set(events.Tags()["images"])
        assert {"train/loss", "train/reconstruction", "train/ssim", "train/smoothness", "val/loss", "val/abs_rel"} <= scalars
        assert {"depth/disp_frame0", "warped/1_from_0", "mask/1_from_0", "warped/0_from_1"} <= images

    def test_without_ground_truth_best_is_the_photometric_loss(self, tmp_path: Path) -> None:
        root = write_corridor_dataset(tmp_path / "data", num_train=4, num_val=2)
        for path in (root / "corridor").glob("*_depth.npy"):
            path.unlink()
        result = train(tiny_config(root), tmp_path / "run")
        metrics = result.val_metrics
        assert result.best_metric == "photometric" and "abs_rel" not in metrics
        assert result.best_value == pytest.approx(metrics["photometric"])
        # The photometric value is the validation loss without its weighted smoothness term.
        loss_config = tiny_config(root).loss
        assert metrics["photometric"] == pytest.approx(
            loss_config.reconstruction_weight * metrics["loss/reconstruction"]
            + loss_config.ssim_weight * metrics["loss/ssim"]
        )
        assert metrics["loss"] - metrics["photometric"] == pytest.approx(
            loss_config.smoothness_weight * metrics["loss/smoothness"]
        )
        with pytest.raises(ValueError, match="select_by=abs_rel needs ground-truth depth in the validation split val"):
            train(tiny_config(root, "train.select_by=abs_rel"), tmp_path / "run2")

    @pytest.mark.parametrize("select_by", ["photometric", "loss"])
    def test_select_by(self, corridor_root: Path, tmp_path: Path, select_by: str) -> None:
        result = train(tiny_config(corridor_root, f"train.select_by={select_by}", "train.epochs=2"), tmp_path / "run")
        values = [m["val"][select_by] for m in read_jsonl(tmp_path / "run" / "metrics.jsonl")]
        assert result.best_metric == select_by and result.best_value == pytest.approx(min(values))
        assert load_checkpoint(result.best_checkpoint)["best_value"] == pytest.approx(min(values))

    def test_collapse_is_warned_recorded_and_reported(
        self, corridor_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
    ) -> None:
        """A depth network forced to one depth everywhere: one warning line naming the causes,
        TensorBoard's text and scalar, metrics.jsonl and the result all say so."""
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        monkeypatch.setattr(trainer_module, "build_models", flat_depth_models)
        result = train(tiny_config(corridor_root, "train.epochs=2", "train.collapse_check_from=4"), tmp_path / "run")
        out = capsys.readouterr().out
        warnings = [line for line in out.splitlines() if "collapsed" in line]
        # Two validations, both flat: the warning is written once, when the depth collapses.
        assert len(warnings) == 1, out
        for cause in ("parallax", "rotation", "moving ahead"):
            assert cause in warnings[0]
        metrics = read_jsonl(tmp_path / "run" / "metrics.jsonl")
        assert [m["collapse"] for m in metrics] == [True, True]
        assert [m["val"]["depth_spread"] for m in metrics] == [0.0, 0.0]
        assert result.collapse_warning is not None and "at step 8" in result.collapse_warning
        events = EventAccumulator(str(tmp_path / "run" / "tensorboard"), size_guidance={"tensors": 0})
        events.Reload()
        assert "val/depth_spread" in events.Tags()["scalars"]
        assert "warnings/collapse/text_summary" in events.Tags()["tensors"]

    def test_rotation_consistency_trains_and_is_logged(self, corridor_root: Path, tmp_path: Path) -> None:
        config = tiny_config(
            corridor_root, "train.max_steps=3", "loss.rotation_consistency_weight=1.0", "model.pose_input=affine_flow"
        )
        train(config, tmp_path / "run")
        logged = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
        assert all(row["rotation_consistency"] > 0 for row in logged if "loss" in row)
        # Validation leaves it out: its turns are random.
        metrics = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
        assert not any("rotation_consistency" in key for row in metrics for key in row.get("val", {}))

    def test_vehicle_motion_model_trains_with_the_hand_held_recipe(self, corridor_root: Path, tmp_path: Path) -> None:
        """`model.motion_model=vehicle` beside the three options that touch the motions (the
        consistency term compares rotations only, the refinement turns the vehicle's motions)."""
        config = tiny_config(corridor_root, "train.max_steps=3", "model.motion_model=vehicle",
                             "model.pose_input=refined_affine_flow", "loss.rotation_consistency_weight=1.0",
                             "loss.refine_motion=1")
        train(config, tmp_path / "run")
        logged = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
        assert all(math.isfinite(row["loss"]) and row["rotation_consistency"] > 0 for row in logged if "loss" in row)

    def test_collapse_warning_rule(self) -> None:
        config = TrainConfig(collapse_spread=0.1, collapse_check_from=300)
        assert "at step 300" in trainer_module.collapse_warning(0.099, config, 300)
        assert trainer_module.collapse_warning(0.1, config, 300) is None  # at the threshold: not below it
        # An untrained network is flat too: validations before collapse_check_from are not checked.
        assert trainer_module.collapse_warning(0.0, config, 299) is None
        assert trainer_module.collapse_warning(0.0, TrainConfig(collapse_spread=0.0), 10_000) is None

    def test_no_collapse_warning_before_the_first_checked_step(self, corridor_root: Path, tmp_path: Path) -> None:
        # Two steps leave the networks near their initialisation, whose depth is near-constant.
        result = train(tiny_config(corridor_root, "train.max_steps=2"), tmp_path / "run")
        assert 0 < result.val_metrics["depth_spread"] < TrainConfig().collapse_spread
        assert result.collapse_warning is None
        assert read_jsonl(tmp_path / "run" / "metrics.jsonl")[-1]["collapse"] is False

    def test_ema_weights_are_validated_and_saved_and_raw_ones_resume(self, corridor_root: Path, tmp_path: Path) -> None:
        decay = 0.5
        ema = (f"train.ema_decay={decay}", "train.epochs=2", "train.deterministic=true")
        train(tiny_config(corridor_root, *ema, "train.max_steps=2"), tmp_path / "run")
        state = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
        raw = state["train_weights"]["depth_net"]
        # By hand: after step 1 the average is a copy; step 2 mixes in the raw weights with the
        # warmed-up decay min(0.5, 3 / 12) = 0.25.
        first = train(tiny_config(corridor_root, "train.deterministic=true", "train.max_steps=1"), tmp_path / "one")
        w1 = load_checkpoint(first.last_checkpoint)["depth_net"]
        averaged = [name for name, value in raw.items() if value.is_floating_point() and "running" not in name]
        assert averaged and any(not torch.equal(raw[name], w1[name]) for name in averaged)
        for name in averaged:
            torch.testing.assert_close(state["depth_net"][name], 0.25 * w1[name] + 0.75 * raw[name])
        depth_net, _, _ = load_models(tmp_path / "run" / "checkpoints" / "last.pt", device="cpu")
        for name, value in depth_net.state_dict().items():
            torch.testing.assert_close(value, state["depth_net"][name])
        # Resumed, the run continues from the raw weights and the averages like an uninterrupted one.
        resumed = train(tiny_config(corridor_root, *ema, "train.max_steps=4"), tmp_path / "run", resume=True)
        straight = train(tiny_config(corridor_root, *ema, "train.max_steps=4"), tmp_path / "straight")
        a, b = load_checkpoint(resumed.last_checkpoint), load_checkpoint(straight.last_checkpoint)
        for key in ("depth_net", "pose_net"):
            for name, value in a[key].items():
                torch.testing.assert_close(value, b[key][name])
            for name, value in a["train_weights"][key].items():
                torch.testing.assert_close(value, b["train_weights"][key][name])

    def test_ema_decay_warms_up(self) -> None:
        assert trainer_module.ema_decay_at(0.99, 0) == pytest.approx(0.1)
        assert trainer_module.ema_decay_at(0.99, 90) == pytest.approx(0.91)
        assert trainer_module.ema_decay_at(0.99, 10_000) == 0.99

    def test_fused_adam_equals_the_loop(self) -> None:
        # The run's fused Adam against torch's per-parameter loop, weight decay on, a few steps.
        cfg = dataclasses.replace(Config().train, weight_decay=0.05)
        torch.manual_seed(0)
        params = [torch.randn(shape, requires_grad=True) for shape in ((16, 3, 7, 7), (16,), (6, 16))]
        start = [p.detach().clone() for p in params]
        copies = [p.detach().clone().requires_grad_() for p in params]
        fused = trainer_module.make_optimizer(params, cfg)
        loop = torch.optim.Adam(copies, lr=cfg.lr, betas=(cfg.beta1, cfg.beta2), weight_decay=0.05, foreach=False)
        assert fused.defaults["fused"] and not loop.defaults["fused"]
        for _ in range(5):
            for p, q in zip(params, copies):
                p.grad = torch.randn_like(p)
                q.grad = p.grad.clone()
            fused.step()
            loop.step()
        for p, q, p0 in zip(params, copies, start):
            assert (p - p0).abs().min() > 0  # every weight moved
            torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-8)

    def test_max_steps_and_time_budget(self, corridor_root: Path, tmp_path: Path) -> None:
        result = train(tiny_config(corridor_root, "train.max_steps=3", "train.epochs=5"), tmp_path / "a")
        assert (result.step, result.stop_reason) == (3, "max_steps")
        # Stopping mid-epoch still validates and checkpoints.
        assert [m["step"] for m in read_jsonl(tmp_path / "a" / "metrics.jsonl")] == [3]
        assert load_checkpoint(result.last_checkpoint)["step"] == 3
        result = train(tiny_config(corridor_root, "train.time_budget_s=0.001", "train.epochs=5"), tmp_path / "b")
        assert (result.step, result.stop_reason) == (1, "time_budget")

    def test_step_checkpoints(self, corridor_root: Path, tmp_path: Path) -> None:
        config = tiny_config(corridor_root, "train.checkpoint_every=2", "train.keep_step_checkpoints=true")
        train(config, tmp_path / "run")
        names = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
        assert names == ["best.pt", "last.pt", "step_0000002.pt", "step_0000004.pt"]
        assert load_checkpoint(tmp_path / "run" / "checkpoints" / "step_0000002.pt")["step"] == 2


class TestRunFolder:
    def test_refuses_to_overwrite_a_run(self, corridor_root: Path, tmp_path: Path) -> None:
        train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")
        with pytest.raises(ValueError, match="already holds a run.*--resume"):
            train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")

    def test_resume_needs_a_checkpoint(self, corridor_root: Path, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="last.pt: checkpoint not found"):
            train(tiny_config(corridor_root), tmp_path / "run", resume=True)

    def test_resume_refuses_a_different_experiment(self, corridor_root: Path, tmp_path: Path) -> None:
        train(tiny_config(corridor_root, "train.max_steps=1"), tmp_path / "run")
        with pytest.raises(ValueError, match="different model.width, train.lr"):
            train(tiny_config(corridor_root, "train.lr=1e-3", "model.width=0.25"), tmp_path / "run", resume=True)

    def test_resume_ignores_the_camera_options_of_a_run_that_did_not_learn_it(
        self, corridor_root: Path, tmp_path: Path
    ) -> None:
        # A run written when these options had other defaults (2026-12-20) resumes under today's;
        # they change nothing without model.learn_intrinsics. With it they are the architecture.
        then = ("model.intrinsics_head=features", "model.focal_relative_motion=false", "model.square_pixels=false")
        train(tiny_config(corridor_root, "train.max_steps=1", *then), tmp_path / "run")
        assert train(tiny_config(corridor_root, "train.max_steps=2"), tmp_path / "run", resume=True).step == 2
        train(tiny_config(corridor_root, "train.max_steps=1", "model.learn_intrinsics=true", *then), tmp_path / "learn")
        with pytest.raises(ValueError, match="different model.focal_relative_motion, model.intrinsics_head, model.square"):
            train(tiny_config(corridor_root, "train.max_steps=2", "model.learn_intrinsics=true"), tmp_path / "learn",
                  resume=True)

    def test_resume_may_run_longer(self, corridor_root: Path, tmp_path: Path) -> None:
        train(tiny_config(corridor_root, "train.max_steps=2"), tmp_path / "run")
        result = train(tiny_config(corridor_root, "train.epochs=2"), tmp_path / "run", resume=True)
        assert result.step == 8 and result.stop_reason == "finished"
        assert [m["step"] for m in read_jsonl(tmp_path / "run" / "metrics.jsonl")] == [2, 4, 8]
        assert [r["step"] for r in read_jsonl(tmp_path / "run" / "train_log.jsonl")] == list(range(1, 9))

    def test_too_few_examples_for_a_batch(self, corridor_root: Path, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="8 examples, fewer than train.batch_size=16"):
            train(tiny_config(corridor_root, "train.batch_size=16"), tmp_path / "run")

    def test_bad_example_surfaces_from_a_worker(self, tmp_path: Path) -> None:
        root = write_corridor_dataset(tmp_path / "data", num_train=4, num_val=1)
        path = root / "corridor" / "000002.jpg"
        path.write_bytes(path.read_bytes()[:200])
        with pytest.raises(FormatError, match="000002.jpg: cannot read image") as info:
            train(tiny_config(root, "data.num_workers=1", "data.augment=false"), tmp_path / "run")
        assert "Traceback" not in str(info.value)


def _nan_losses(monkeypatch: pytest.MonkeyPatch, bad_calls: set[int] | None, kind: str = "loss") -> None:
    """Make `compute_losses` non-finite on the given calls (all when None), in the loss or only
    in the gradient (a finite loss whose backward pass produces NaN)."""
    original = trainer_module.compute_losses
    calls = {"n": 0}

    def patched(images, disps, egomotion, K, cfg, *more):
        calls["n"] += 1
        loss, terms, visuals = original(images, disps, egomotion, K, cfg, *more)
        if bad_calls is None or calls["n"] in bad_calls:
            if kind == "loss":
                loss = loss * float("nan")
            else:
                # where() passes a zero gradient to sqrt(-x), whose backward then gives 0 * inf = NaN.
                never = torch.zeros((), dtype=torch.bool)
                loss = loss + torch.where(never, torch.sqrt(-egomotion.abs().sum() - 1.0), torch.zeros(()))
        return loss, terms, visuals

    monkeypatch.setattr(trainer_module, "compute_losses", patched)


class TestNonFiniteGuard:
    @pytest.mark.parametrize("kind", ["loss", "gradient"])
    def test_skipped_step_leaves_everything_untouched(self, monkeypatch: pytest.MonkeyPatch, kind: str) -> None:
        config = tiny_config(Path("unused"))
        torch.manual_seed(0)
        depth_net, pose_net = build_models(config.model)
        optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)
        images = torch.rand(2, 3, 3, HEIGHT, WIDTH)
        K = torch.tensor(corridor_intrinsics(HEIGHT, WIDTH), dtype=torch.float32).expand(2, 3, 3)
        assert train_step(depth_net, pose_net, optimizer, images, K, config, "fp32").skipped is None
        before = (
            {k: v.clone() for k, v in depth_net.state_dict().items()},
            {k: v.clone() for k, v in pose_net.state_dict().items()},
            {k: {n: t.clone() for n, t in s.items()} for k, s in optimizer.state_dict()["state"].items()},
        )
        _nan_losses(monkeypatch, None, kind)
        outcome = train_step(depth_net, pose_net, optimizer, images, K, config, "fp32")
        assert outcome.skipped == kind
        for saved, module in zip(before[:2], (depth_net, pose_net)):
            for key, value in module.state_dict().items():
                assert torch.equal(value, saved[key]), key  # batch-norm statistics included
        for index, entry in optimizer.state_dict()["state"].items():
            for name, value in entry.items():
                assert torch.equal(value, before[2][index][name]), (index, name)
        assert all(p.grad is None for p in depth_net.parameters())

    def test_isolated_bad_steps_are_logged_and_training_goes_on(
        self, corridor_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        _nan_losses(monkeypatch, {2, 3})  # training steps 2 and 3 (validation comes after)
        result = train(tiny_config(corridor_root), tmp_path / "run")
        assert result.step == 4
        skipped = [r for r in read_jsonl(tmp_path / "run" / "train_log.jsonl") if "skipped" in r]
        assert [r["step"] for r in skipped] == [2, 3]
        assert all(r["skipped"] == "loss" and len(r["names"]) == 2 for r in skipped)
        assert all(name.startswith("corridor/") for r in skipped for name in r["names"])
        assert load_checkpoint(result.last_checkpoint)["nonfinite_streak"] == 0

    def test_stops_after_five_in_a_row(self, corridor_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        _nan_losses(monkeypatch, None, "gradient")
        with pytest.raises(TrainingDiverged, match=r"step 5: 5 steps in a row had a non-finite gradient .*corridor/"):
            train(tiny_config(corridor_root, "train.epochs=3"), tmp_path / "run")
        skipped = [r for r in read_jsonl(tmp_path / "run" / "train_log.jsonl") if "skipped" in r]
        assert len(skipped) == 5


def _small_step_inputs(config: Config):
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)
    images = torch.rand(2, 3, 3, HEIGHT, WIDTH)
    K = torch.tensor(corridor_intrinsics(HEIGHT, WIDTH), dtype=torch.float32).expand(2, 3, 3)
    return depth_net, pose_net, optimizer, images, K


class TestDeviceReads:
    """On an accelerator every value read back stalls its queue: a step reads one (CPU stand-in:
    the Python-level reads of tensors are counted)."""

    def test_a_step_reads_one_value(self, monkeypatch: pytest.MonkeyPatch) -> None:
        config = tiny_config(Path("unused"))
        depth_net, pose_net, optimizer, images, K = _small_step_inputs(config)
        train_step(depth_net, pose_net, optimizer, images, K, config, "fp32")
        # Adam's step counters live on the CPU whatever the device of the weights.
        counters = {id(state["step"]) for state in optimizer.state.values()}
        reads = []
        for name in ("__float__", "__bool__", "__int__", "__format__", "item", "tolist"):
            original = getattr(torch.Tensor, name)

            def counted(self, *args, _original=original, _name=name, **kwargs):
                if id(self) not in counters:
                    reads.append(_name)
                return _original(self, *args, **kwargs)

            monkeypatch.setattr(torch.Tensor, name, counted)
        outcome = train_step(depth_net, pose_net, optimizer, images, K, config, "fp32")
        assert reads == ["tolist"]  # the combined non-finite flag
        scalars = outcome.scalars()
        assert len(reads) == 2 and set(scalars) == {"loss", "grad_norm", *outcome.terms}
        assert scalars["loss"] == scalars["total"] > 0 and scalars["grad_norm"] > 0

    def test_ranks_agree_on_stopping_every_few_steps(self, corridor_root: Path, tmp_path: Path, monkeypatch) -> None:
        # A torchrun process faked: rank 0 of 2, no process group; the agreements are recorded.
        steps = {"done": 0}
        agreements = []
        step = trainer_module.train_step

        def counted_step(*args):
            steps["done"] += 1
            return step(*args)

        def recorded_agreement(value, info, device):
            agreements.append(steps["done"])
            return value

        monkeypatch.setattr(trainer_module, "env_dist_info", lambda: trainer_module.DistInfo(0, 0, 2))
        monkeypatch.setattr(trainer_module, "init_distributed", lambda device: None)
        monkeypatch.setattr(trainer_module, "DistributedDataParallel", lambda module, device_ids: module)
        monkeypatch.setattr(trainer_module, "train_step", counted_step)
        monkeypatch.setattr(trainer_module, "max_over_ranks", recorded_agreement)
        every = 3
        monkeypatch.setattr(trainer_module, "STOP_AGREEMENT_EVERY", every)
        overrides = ("train.epochs=100", "train.log_every=2", "train.image_log_every=0", "train.batch_size=4")
        result = train(tiny_config(corridor_root, *overrides, f"train.max_steps={every + 2}"), tmp_path / "a")
        assert (result.step, result.stop_reason) == (every + 2, "max_steps")
        assert agreements == [0, every, every + 2]  # before the first step, every N, the limit
        # A spent time budget on a rank stops every rank together, at the next agreement.
        agreements.clear()
        steps["done"] = 0
        result = train(tiny_config(corridor_root, *overrides, "train.time_budget_s=1e-9"), tmp_path / "b")
        assert (result.step, result.stop_reason) == (every, "time_budget") and agreements == [0, every]


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_step_synchronises_once() -> None:
    config = tiny_config(Path("unused"), "train.device=cuda")
    depth_net, pose_net, optimizer, images, K = _small_step_inputs(config)
    depth_net.cuda(), pose_net.cuda()
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)
    images, K = images.cuda(), K.cuda()
    train_step(depth_net, pose_net, optimizer, images, K, config, "fp32")  # warm-up: lazy initialisations
    torch.cuda.synchronize()
    import warnings

    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            outcome = train_step(depth_net, pose_net, optimizer, images, K, config, "fp32")
    finally:
        torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message)]
    assert outcome.skipped is None and len(syncs) <= 1, [str(w.message) for w in syncs]


def _run_child(data: Path, run: Path, delay: float, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, str(HERE / "run_training.py"), str(data), str(run), str(delay), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _wait_for(path: Path, process: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"child exited with {process.returncode} before {path} appeared:\n{process.stderr.read()}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"{path} did not appear within {timeout} s")
        time.sleep(0.02)


def _finish(process: subprocess.Popen, timeout: float = 300.0) -> tuple[int, str, str]:
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out, err


class TestKillAndResume:
    def test_sigkill_then_resume_is_bit_identical(self, corridor_root: Path, tmp_path: Path) -> None:
        # 3 epochs of 4 steps, a checkpoint every 2 steps, augmentations on, deterministic mode.
        reference = tmp_path / "reference"
        code, _, err = _finish(_run_child(corridor_root, reference, 0.0, "--epochs", "3"))
        assert code == 0, err

        killed = tmp_path / "killed"
        child = _run_child(corridor_root, killed, 0.5, "--epochs", "3")
        _wait_for(killed / "checkpoints" / "last.pt", child)
        child.send_signal(signal.SIGKILL)
        code, _, _ = _finish(child)
        assert code == -signal.SIGKILL
        interrupted_at = load_checkpoint(killed / "checkpoints" / "last.pt")["step"]
        assert 2 <= interrupted_at < 12

        code, _, err = _finish(_run_child(corridor_root, killed, 0.0, "--resume", "--epochs", "3"))
        assert code == 0, err
        a = load_checkpoint(reference / "checkpoints" / "last.pt")
        b = load_checkpoint(killed / "checkpoints" / "last.pt")
        assert a["step"] == b["step"] == 12
        for part in ("depth_net", "pose_net"):
            for key in a[part]:
                assert torch.equal(a[part][key], b[part][key]), (part, key)
        for index, entry in a["optimizer"]["state"].items():
            for name, value in entry.items():
                assert torch.equal(value, b["optimizer"]["state"][index][name]), (index, name)
        # The logs of the resumed run hold each step once, with the same losses.
        losses = lambda run: [(r["step"], r["loss"]) for r in read_jsonl(run / "train_log.jsonl")]  # noqa: E731
        assert losses(killed) == losses(reference)
        val = lambda run: [(m["step"], m["val"]["abs_rel"]) for m in read_jsonl(run / "metrics.jsonl")]  # noqa: E731
        assert val(killed) == val(reference)

    def test_sigterm_writes_a_checkpoint_and_exits_cleanly(self, corridor_root: Path, tmp_path: Path) -> None:
        run = tmp_path / "run"
        child = _run_child(corridor_root, run, 0.5, "--epochs", "3")
        _wait_for(run / "checkpoints" / "last.pt", child)
        child.send_signal(signal.SIGTERM)
        code, _, err = _finish(child)
        assert code == 0, err
        assert "SIGTERM received at step" in err and "--resume" in err
        stopped_at = int(err.split("SIGTERM received at step ")[1].split(";")[0])
        assert load_checkpoint(run / "checkpoints" / "last.pt")["step"] == stopped_at < 12
        code, out, err = _finish(_run_child(corridor_root, run, 0.0, "--resume", "--epochs", "3"))
        assert code == 0, err
        assert "finished at step 12" in out
        assert yaml.safe_load((run / "config.yaml").read_text())["train"]["deterministic"] is True


@pytest.mark.slow
def test_training_lowers_the_depth_error(tmp_path: Path) -> None:
    """The "it learns" test: a short run on the rendered corridor clearly lowers the
    median-scaled abs rel against ground truth, below both the untrained networks and the best
    constant depth (which an untrained or collapsed network amounts to).

    The smoothness term is off: on unnormalised disparity (the release's form) it makes a run
    this short collapse to a constant depth, the cheapest way to flatten disparity.

    Measured over train.seed 0-4 (AMD EPYC Zen 3, AVX2, fp32; 16 validation examples, constant
    0.397): trained Abs Rel 0.220, 0.240, 0.288, 0.267, 0.286 = 0.55, 0.60, 0.73, 0.67, 0.72 of the
    constant and 0.32, 0.47, 0.69, 0.34, 0.75 of the untrained networks; validation depth_spread
    0.56, 0.78, 0.73, 0.83, 0.96 (the truth's 0.92). The bounds sit 14 %, 17 % and 88 % beyond the
    worst seed. The run's earlier length (150 steps of batch 4) was chaotic: over the same seeds it
    ended at 0.74, 1.55, 0.99, 1.01, 1.67 of the constant, and seed 0's spread of 0.269 fired the
    collapse warning on this CPU, where it had passed on AVX-512 machines by their rounding.
    """
    height, width = 24, 72
    root = write_corridor_dataset(tmp_path / "data", num_train=160, num_val=16, height=height, width=width)
    config = tiny_config(
        root,
        f"data.height={height}",
        f"data.width={width}",
        "model.width=0.25",
        "model.pose_width=0.25",
        "loss.smoothness_weight=0",
        "train.batch_size=8",
        "train.lr=1e-3",
        "train.max_steps=300",
        "train.epochs=100",
        "train.log_every=100",
        "train.image_log_every=0",
        "train.checkpoint_every=1000",
        "train.collapse_check_from=300",  # the run's one validation, at its end
        # fp32, not auto: this machine-independent bound is measured in fp32; bf16's rounding
        # differs between CPUs (AMX on Intel, AVX512-BF16 on AMD, emulated elsewhere).
        "train.precision=fp32",
    )
    torch.manual_seed(config.train.seed)
    depth_net, pose_net = build_models(config.model)  # the same initial weights train() starts from
    val = ExampleDataset(config.data, "val")
    untrained = validate(depth_net, pose_net, val, config, torch.device("cpu"), "fp32")["abs_rel"]
    constant = average_metrics(
        [
            compute_depth_metrics(gt, np.ones_like(gt), 1e-3, 80.0, crop=None)
            for sample in (val[i] for i in range(len(val)))
            for gt in sample["depth"][:, 0].numpy()
        ]
    )["abs_rel"]
    result = train(config, tmp_path / "run")
    trained = result.val_metrics["abs_rel"]
    assert trained < 0.9 * untrained and trained < 0.85 * constant, (untrained, constant, trained)
    # A run that learns is not taken for a collapse.
    assert result.collapse_warning is None, result.val_metrics["depth_spread"]


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_run_loads_on_cpu(corridor_root: Path, tmp_path: Path) -> None:
    result = train(tiny_config(corridor_root, "train.device=cuda", "train.max_steps=2"), tmp_path / "run")
    assert result.step == 2 and "abs_rel" in result.val_metrics
    depth_net, _, config = load_models(result.last_checkpoint, device="cpu")
    assert config.train.device == "cuda" and next(depth_net.parameters()).device.type == "cpu"


def test_resume_restores_only_the_gpus_that_exist(monkeypatch: pytest.MonkeyPatch) -> None:
    # A checkpoint written on 8 GPUs, resumed where one is visible (faked: no GPU here).
    state = trainer_module._rng_state()
    state["cuda"] = [torch.full((16,), index, dtype=torch.uint8) for index in range(8)]
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, device="cuda": restored.append((int(s[0]), device)))
    trainer_module._set_rng_state(state)
    assert restored == [(0, 0)]


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_run_with_icp_and_resume(corridor_root: Path, tmp_path: Path) -> None:
    overrides = ("train.device=cuda", "loss.icp_weight=0.1", "train.max_steps=2")
    result = train(tiny_config(corridor_root, *overrides), tmp_path / "run")
    assert result.step == 2 and math.isfinite(result.val_metrics["loss"])
    log = read_jsonl(tmp_path / "run" / "train_log.jsonl")
    assert all("skipped" not in r and math.isfinite(r["icp"]) for r in log)
    resumed = train(tiny_config(corridor_root, *overrides[:2], "train.max_steps=3"), tmp_path / "run", resume=True)
    assert resumed.step == 3


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_resume_from_a_run_with_more_gpus() -> None:
    state = trainer_module._rng_state()
    saved = torch.cuda.get_rng_state(0)
    state["cuda"] = [saved] * (torch.cuda.device_count() + 7)
    torch.cuda.manual_seed_all(123)
    trainer_module._set_rng_state(state)
    assert torch.equal(torch.cuda.get_rng_state(0), saved)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_deterministic_is_refused(corridor_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="CPU guarantee"):
        train(tiny_config(corridor_root, "train.device=cuda", "train.deterministic=true"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_refined_motions_pair_each_frame_with_the_next():
    """Frame k+1 is frame k warped by a known motion through frame k+1's depth: the refinement,
    started at the right translations and no turn, finds the turn of `T_k_{k+1}` for each k."""
    from vid2depth.geometry.camera import make_intrinsics
    from vid2depth.geometry.pose import pose_vec_to_mat
    from vid2depth.geometry.warp import inverse_warp

    height, width = 32, 96
    generator = torch.Generator().manual_seed(0)
    first = torch.nn.functional.interpolate(torch.rand(2, 3, 8, 24, generator=generator), size=(height, width),
                                            mode="bicubic", align_corners=False).clamp(0, 1)
    depth = (8.0 - 4.0 * torch.linspace(0, 1, height)[:, None].expand(height, width)).expand(2, 1, height, width)
    K = make_intrinsics(83.0, 83.0, (width - 1) / 2, (height - 1) / 2).expand(2, 3, 3)
    true = torch.tensor([[[0.0, 0.0, 0.1, 0.0, 0.02, 0.0], [0.02, 0.0, 0.1, 0.01, -0.01, 0.0]]] * 2)
    frames = [first]
    for k in range(2):
        frames.append(inverse_warp(frames[-1], depth, pose_vec_to_mat(true[:, k]), K)[0])
    images = torch.stack(frames, dim=1)  # (B, 3, 3, H, W)
    disps = (1.0 / depth)[:, None].expand(2, 3, 1, height, width)
    start = true.clone()
    start[..., 3:] = 0.0  # the translations right, no turn
    refined = trainer_module.refined_motions(images, disps, start, K, 10)
    assert torch.equal(refined[..., :3], start[..., :3])  # the translation is held
    # Turns of 10-20 mrad. The largest error over the first frame's generator seeds 0-5 (AMD
    # EPYC Zen 3, AVX2, fp32): 1.6e-4, 2.2e-4, 1.6e-4, 2.2e-4, 1.5e-4, 1.9e-4; 4.5x inside the bound.
    assert (refined[..., 3:] - true[..., 3:]).abs().max() < 1e-3


def test_refine_motion_feeds_the_losses_and_pulls_the_network(corridor_root: Path, tmp_path: Path, monkeypatch):
    seen = []
    original = trainer_module.compute_losses

    def recording(images, disps, egomotion, K, cfg, *more):
        seen.append(egomotion)
        return original(images, disps, egomotion, K, cfg, *more)

    monkeypatch.setattr(trainer_module, "compute_losses", recording)
    config = tiny_config(corridor_root, "train.max_steps=2", "loss.refine_motion=2")
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    images = torch.rand(2, 3, 3, HEIGHT, WIDTH)
    K = torch.from_numpy(corridor_intrinsics(HEIGHT, WIDTH)).float()[None].expand(2, 3, 3)
    loss, terms, _, disps = trainer_module.forward_losses(depth_net, pose_net, images, K, config, "fp32")
    predicted = pose_net(images.reshape(2, 9, HEIGHT, WIDTH)).float()
    expected = trainer_module.refined_motions(images, torch.stack([d[0] for d in disps], dim=1), predicted, K, 2)
    assert torch.allclose(seen[0], expected, atol=1e-5) and not torch.allclose(seen[0], predicted, atol=1e-5)
    assert terms["motion_refinement"] > 0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pose_net.parameters())
    # A run logs the term; 0 steps (the paper's) leaves it out.
    train(config, tmp_path / "run")
    logged = [json.loads(line) for line in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    assert all(row["motion_refinement"] > 0 for row in logged if "loss" in row)
    with pytest.raises(ValueError, match="refine_motion"):
        tiny_config(corridor_root, "loss.refine_motion=-1")
    with pytest.raises(ValueError, match="refine_motion aligns at a quarter"):
        Config().with_overrides(["loss.refine_motion=1", "loss.num_scales=1", "data.height=30"])
