from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from vid2depth.config import Config, ModelConfig
from vid2depth.models import build_models
from vid2depth.training.checkpoint import (
    atomic_write,
    load_checkpoint,
    load_models,
    save_checkpoint,
    state_digest,
)

CONFIG = Config(model=ModelConfig(width=0.125))


def model_state(config: Config = CONFIG) -> dict:
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    return {
        "config": config.to_dict(),
        "depth_net": depth_net.state_dict(),
        "pose_net": pose_net.state_dict(),
        "step": 12,
        "rng": {"torch": torch.get_rng_state(), "python": {"internal": [1, 2, 3], "gauss": None}},
        "best_value": 0.25,
    }


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save_checkpoint(tmp_path / "ckpt" / "last.pt", model_state())


class TestRoundTrip:
    def test_save_load(self, saved: Path) -> None:
        state = load_checkpoint(saved)
        expected = model_state()
        assert state["step"] == 12 and state["best_value"] == 0.25
        assert state["config"] == expected["config"]
        for key, value in expected["depth_net"].items():
            torch.testing.assert_close(state["depth_net"][key], value)
        assert torch.equal(state["rng"]["torch"], expected["rng"]["torch"])

    def test_loads_with_weights_only(self, saved: Path) -> None:
        state = torch.load(saved, weights_only=True)
        assert state["format_version"] == 1 and len(state["digest"]) == 64

    def test_no_temporary_files_left(self, saved: Path) -> None:
        assert [p.name for p in saved.parent.iterdir()] == ["last.pt"]

    def test_overwrite_replaces(self, saved: Path) -> None:
        state = model_state()
        state["step"] = 13
        save_checkpoint(saved, state)
        assert load_checkpoint(saved)["step"] == 13

    def test_missing_required_entries(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="lacks"):
            save_checkpoint(tmp_path / "x.pt", {"config": {}})

    def test_digest_sees_every_value(self) -> None:
        state = model_state()
        digest = state_digest(state)
        state["depth_net"] = dict(state["depth_net"])
        key = next(iter(state["depth_net"]))
        changed = state["depth_net"][key].clone()
        changed.view(-1)[0] += 1e-6
        assert state_digest({**state, "depth_net": {**state["depth_net"], key: changed}}) != digest
        assert state_digest({**state, "step": 13}) != digest
        assert state_digest({**state, "digest": "ignored"}) == digest
        with pytest.raises(TypeError, match="builtin"):
            state_digest({"x": object()})


class TestRefused:
    def test_missing(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match="nope.pt"):
            load_checkpoint(tmp_path / "nope.pt")

    def test_truncated(self, saved: Path) -> None:
        data = saved.read_bytes()
        saved.write_bytes(data[: len(data) // 2])
        with pytest.raises(ValueError, match=f"{saved}: not a readable checkpoint"):
            load_checkpoint(saved)

    def test_flipped_bytes_anywhere(self, saved: Path) -> None:
        data = saved.read_bytes()
        for position in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
            corrupt = bytearray(data)
            corrupt[position] ^= 0xFF
            saved.write_bytes(bytes(corrupt))
            with pytest.raises(ValueError, match=str(saved)):
                load_checkpoint(saved)

    def test_edited_value(self, saved: Path) -> None:
        state = torch.load(saved, weights_only=True)
        state["step"] = 99
        torch.save(state, saved)
        with pytest.raises(ValueError, match="does not match its digest"):
            load_checkpoint(saved)

    def test_unsafe_pickle(self, saved: Path) -> None:
        class Exploit:
            def __reduce__(self):
                return (os.system, ("echo pwned",))

        torch.save({"config": Exploit()}, saved)
        with pytest.raises(ValueError, match=f"{saved}: not a readable checkpoint"):
            load_checkpoint(saved)

    def test_not_ours(self, saved: Path) -> None:
        torch.save({"weights": torch.zeros(3)}, saved)
        with pytest.raises(ValueError, match="not a vid2depth checkpoint"):
            load_checkpoint(saved)

    def test_future_format(self, saved: Path) -> None:
        state = torch.load(saved, weights_only=True)
        state["format_version"] = 2
        state["digest"] = state_digest(state)
        torch.save(state, saved)
        with pytest.raises(ValueError, match="format 2 is not supported"):
            load_checkpoint(saved)


class TestAtomicWrite:
    def test_failed_write_keeps_the_old_file(self, tmp_path: Path) -> None:
        path = tmp_path / "f.bin"
        atomic_write(path, lambda handle: handle.write(b"old"))

        def fail(handle) -> None:
            handle.write(b"partial")
            raise RuntimeError("disk full")

        with pytest.raises(RuntimeError, match="disk full"):
            atomic_write(path, fail)
        assert path.read_bytes() == b"old"
        assert [p.name for p in tmp_path.iterdir()] == ["f.bin"]


class TestLoadModels:
    def test_rebuilds_from_the_file_alone(self, saved: Path) -> None:
        depth_net, pose_net, config = load_models(saved, device="cpu")
        assert config == CONFIG
        assert not depth_net.training and not pose_net.training
        torch.manual_seed(0)
        reference, reference_pose = build_models(CONFIG.model)
        reference.eval()
        reference_pose.eval()
        image = torch.rand(1, 3, 32, 96)
        with torch.no_grad():
            torch.testing.assert_close(depth_net(image)[0], reference(image)[0])
            stack = torch.rand(1, 9, 32, 96)
            torch.testing.assert_close(pose_net(stack), reference_pose(stack))

    def test_default_device(self, saved: Path) -> None:
        depth_net, _, _ = load_models(saved)
        expected = "cuda" if torch.cuda.is_available() else "cpu"
        assert next(depth_net.parameters()).device.type == expected

    def test_weights_that_do_not_fit(self, tmp_path: Path) -> None:
        state = model_state()
        state["config"] = Config(model=ModelConfig(width=0.25)).to_dict()
        path = save_checkpoint(tmp_path / "x.pt", state)
        with pytest.raises(ValueError, match="x.pt: weights do not fit"):
            load_models(path)

    def test_invalid_stored_config(self, tmp_path: Path) -> None:
        state = model_state()
        state["config"] = {"train": {"lr": -1.0}}
        path = save_checkpoint(tmp_path / "x.pt", state)
        with pytest.raises(ValueError, match="x.pt: the stored config is invalid"):
            load_models(path)


def test_older_checkpoints_build_the_pose_net_they_were_trained_with(tmp_path):
    # Before model.pose_width and model.pose_norm, the pose net followed model.width and model.batch_norm.
    old = ModelConfig(width=0.25, pose_width=0.25, pose_norm="none", batch_norm=False)
    depth_net, pose_net = build_models(old)
    tree = Config(model=old).to_dict()
    del tree["model"]["pose_width"], tree["model"]["pose_norm"]
    path = save_checkpoint(tmp_path / "old.pt", {"config": tree, "depth_net": depth_net.state_dict(),
                                                  "pose_net": pose_net.state_dict()})
    _, loaded_pose, config = load_models(path, device="cpu")
    assert (config.model.pose_width, config.model.pose_norm) == (0.25, "none")
    assert loaded_pose.convs[0][0].out_channels == 4


def test_older_checkpoints_that_learned_the_camera_build_gordons_head(tmp_path):
    # Before model.intrinsics_head, model.focal_relative_motion and model.square_pixels (2026-12-20)
    # the learned camera was Gordon et al.'s; today's defaults differ.
    old = ModelConfig(learn_intrinsics=True, intrinsics_head="features", focal_relative_motion=False,
                      square_pixels=False)
    depth_net, pose_net = build_models(old)
    tree = Config(model=old).to_dict()
    del tree["model"]["intrinsics_head"], tree["model"]["focal_relative_motion"], tree["model"]["square_pixels"]
    path = save_checkpoint(tmp_path / "old.pt", {"config": tree, "depth_net": depth_net.state_dict(),
                                                  "pose_net": pose_net.state_dict()})
    _, loaded_pose, config = load_models(path, device="cpu")
    assert (config.model.intrinsics_head, config.model.focal_relative_motion, config.model.square_pixels) == (
        "features", False, False)
    assert loaded_pose.intrinsics.linear is not None and not loaded_pose.focal_relative_motion
    assert ModelConfig(learn_intrinsics=True).intrinsics_head == "global"  # what filling guards against


def _older_vehicle_checkpoint(path: Path, **removed) -> Path:
    """A vehicle-model checkpoint as older versions wrote it: the removed fields in its config (at
    their old defaults unless given) and the pose network's zero `mounting` buffer."""
    config = Config(model=ModelConfig(width=0.125, motion_model="vehicle"))
    torch.manual_seed(0)
    depth_net, pose_net = build_models(config.model)
    tree = config.to_dict()
    tree["model"]["learn_mounting"] = False
    tree["data"].update(crop="random", flip=False, rotation_deg=0.0)
    tree["loss"].update(automask_stationary=0.0, automask_full_resolution=False)
    tree["train"].update(lr_decay_fraction=0.0, pose_warmup_steps=0, rotation_pretrain_steps=0,
                         automask_warmup_steps=0, intrinsics_hold_steps=0)
    for key, value in removed.items():
        group, name = key.split("__")
        tree[group][name] = value
    weights = {**pose_net.state_dict(), "mounting": torch.zeros(2)}
    return save_checkpoint(path, {"config": tree, "depth_net": depth_net.state_dict(), "pose_net": weights})


def test_older_checkpoints_with_the_removed_options_at_their_defaults_load(tmp_path):
    path = _older_vehicle_checkpoint(tmp_path / "old.pt")
    _, pose_net, config = load_models(path, device="cpu")
    assert config == Config(model=ModelConfig(width=0.125, motion_model="vehicle"))
    assert "mounting" not in pose_net.state_dict()
    torch.manual_seed(0)
    _, reference = build_models(config.model)
    stack = torch.rand(1, 9, 32, 96)
    with torch.no_grad():
        torch.testing.assert_close(pose_net(stack), reference.eval()(stack))


@pytest.mark.parametrize("removed, message", [
    ({"model__learn_mounting": True}, "model.learn_mounting was removed"),
    ({"train__pose_warmup_steps": 200}, "train.pose_warmup_steps was removed"),
    ({"data__crop": "principal_point"}, "data.crop was removed"),
    ({"model__travel_offset": "both"}, "model.travel_offset=both was removed"),
])
def test_older_checkpoints_that_used_a_removed_option_are_refused_by_name(tmp_path, removed, message):
    path = _older_vehicle_checkpoint(tmp_path / "old.pt", **removed)
    with pytest.raises(ValueError, match=f"old.pt: the stored config is invalid: {message}") as error:
        load_models(path, device="cpu")
    assert "\n" not in str(error.value)
