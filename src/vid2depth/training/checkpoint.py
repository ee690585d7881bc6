"""Checkpoints: atomic writes, safe loads, and models rebuilt from the checkpoint alone.

A checkpoint is a plain dict of tensors and builtin types, so that it loads with
`torch.load(weights_only=True)` (which never runs code from the file). It holds the config as
a plain dict, so `load_models` needs nothing but the path. A content digest over every entry
is stored with it: a file that was truncated, corrupted or edited is refused with a message
naming it, instead of loading wrong weights quietly.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vid2depth.config import Config
from vid2depth.fileio import atomic_write
from vid2depth.models import build_models

FORMAT_VERSION = 1
"""Bumped when the layout of the checkpoint dict changes incompatibly."""
DIGEST_KEY = "digest"
REQUIRED_KEYS = ("format_version", "config", "depth_net", "pose_net")


def _update_digest(hasher: Any, obj: Any) -> None:
    """Feed `obj` (nested dicts, lists, tuples, tensors, builtins) into `hasher`, unambiguously."""
    if isinstance(obj, torch.Tensor):
        tensor = obj.detach().to("cpu").contiguous()
        hasher.update(f"T{tensor.dtype}{tuple(tensor.shape)}|".encode())
        # Raw bytes of any dtype, bfloat16 included, through a uint8 view.
        hasher.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, Mapping):
        hasher.update(f"D{len(obj)}|".encode())
        for key in sorted(obj, key=repr):
            _update_digest(hasher, key)
            _update_digest(hasher, obj[key])
    elif isinstance(obj, (list, tuple)):
        hasher.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)}|".encode())
        for item in obj:
            _update_digest(hasher, item)
    elif obj is None or isinstance(obj, (bool, int, float, str, bytes, torch.dtype, torch.Size)):
        hasher.update(f"{type(obj).__name__}:{obj!r}|".encode())
    else:
        raise TypeError(f"checkpoint entries must be tensors or builtin types, got {type(obj).__name__}")


def state_digest(state: Mapping[str, Any]) -> str:
    """BLAKE2b digest of every entry of `state` except the digest itself."""
    hasher = hashlib.blake2b(digest_size=32)
    _update_digest(hasher, {k: v for k, v in state.items() if k != DIGEST_KEY})
    return hasher.hexdigest()


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> Path:
    """Write `state` to `path` atomically: a temporary file in the same folder, flushed and
    fsynced, then renamed over `path` (so a crash leaves either the old file or the new one).

    Args:
        state: tensors and builtin types only (so it loads with `weights_only=True`); it must
            hold at least `REQUIRED_KEYS`. `format_version` and `digest` are added here.
    """
    path = Path(path)
    payload = {**state, "format_version": FORMAT_VERSION}
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise ValueError(f"checkpoint state for {path} lacks {missing}")
    payload[DIGEST_KEY] = state_digest(payload)
    atomic_write(path, lambda handle: torch.save(payload, handle))
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load and verify a checkpoint written by `save_checkpoint`.

    Raises:
        FileNotFoundError: when `path` does not exist.
        ValueError: naming `path`, when the file is truncated, corrupt, not a vid2depth
            checkpoint, holds anything but tensors and builtin types, or fails its digest.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # zip, pickle and unpickler-allowlist errors all mean: refuse
        # PyTorch's own words (zip readers, unpickler allowlists) mean nothing to a user.
        if "weights only" in str(error).lower() or "weights_only" in str(error):
            reason = "it holds Python objects besides tensors and plain types, which are not loaded for safety"
        else:
            reason = "truncated or not a checkpoint"
        raise ValueError(f"{path}: not a readable checkpoint: {reason}") from None
    if not isinstance(state, dict) or DIGEST_KEY not in state or any(k not in state for k in REQUIRED_KEYS):
        raise ValueError(f"{path}: not a vid2depth checkpoint (missing entries)")
    if state["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format {state['format_version']} is not supported (this version reads {FORMAT_VERSION})"
        )
    if state_digest(state) != state[DIGEST_KEY]:
        raise ValueError(f"{path}: checkpoint content does not match its digest (corrupted or edited)")
    _fill_older_model_fields(state["config"])
    _drop_removed_weights(state)
    return state


REMOVED_WEIGHTS = ("mounting",)
"""Entries of older pose networks' state dicts that no network has any more: the vehicle model's
mount direction, a zero buffer unless `model.learn_mounting` (removed; `vid2depth.config` refuses
a checkpoint that learned it) made it a parameter."""


def _drop_removed_weights(state: dict[str, Any]) -> None:
    for weights in (state, state.get("train_weights", {})):
        pose_net = weights.get("pose_net", {})
        for name in REMOVED_WEIGHTS:
            pose_net.pop(name, None)


def _fill_older_model_fields(config: dict[str, Any]) -> None:
    """Fields of the model group that older checkpoints lack, filled with the values those
    checkpoints were built with, where today's defaults differ (the pose network's width and
    normalisation once followed the depth network's)."""
    model = config.setdefault("model", {})
    model.setdefault("pose_width", model.get("width", 1.0))
    model.setdefault("pose_norm", "batch" if model.get("batch_norm", True) else "none")
    model.setdefault("pose_input", "stack")
    # Written before the learned camera had these options (2026-12-20): it was Gordon et al.'s,
    # not today's defaults.
    model.setdefault("intrinsics_head", "features")
    model.setdefault("focal_relative_motion", False)
    model.setdefault("square_pixels", False)


def load_models(
    path: str | Path, device: str | torch.device | None = None
) -> tuple[nn.Module, nn.Module, Config]:
    """Rebuild both networks from a checkpoint alone, in eval mode.

    Args:
        device: where to put the models; None picks CUDA when available, else the CPU.
    Returns:
        `(depth_net, pose_net, config)`.
    """
    return models_from_state(load_checkpoint(path, map_location="cpu"), path, device)


def models_from_state(
    state: Mapping[str, Any], path: str | Path, device: str | torch.device | None = None
) -> tuple[nn.Module, nn.Module, Config]:
    """`load_models` for a state already read by `load_checkpoint` from `path` (named in errors)."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        config = Config.from_dict(state["config"])
    except ValueError as error:
        raise ValueError(f"{path}: the stored config is invalid: {error}") from None
    depth_net, pose_net = build_models(config.model)
    try:
        depth_net.load_state_dict(state["depth_net"])
        pose_net.load_state_dict(state["pose_net"])
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not fit the stored model config: {error}") from None
    depth_net.to(device).eval()
    pose_net.to(device).eval()
    return depth_net, pose_net, config


def init_weights_from(path: str | Path, config: Config, depth_net: nn.Module, pose_net: nn.Module) -> dict[str, str]:
    """Load both networks' weights from the checkpoint at `path` into `depth_net` and `pose_net`
    (built from `config.model`), for a new run that starts from them (`train.init_from`).

    Returns:
        ``{"path": ..., "digest": ...}`` of the source, for the new run's checkpoints.
    Raises:
        FileNotFoundError / ValueError: as `load_checkpoint`; ValueError naming every field of
            the model group that differs, with both values, when the architectures differ.
    """
    state = load_checkpoint(path, map_location="cpu")
    try:
        source = Config.from_dict(state["config"]).in_effect()["model"]
    except ValueError as error:
        raise ValueError(f"{path}: the stored config is invalid: {error}") from None
    wanted = config.in_effect()["model"]
    differences = [
        f"model.{name} is {source.get(name)!r} there but {wanted.get(name)!r} in this run"
        for name in sorted(set(source) | set(wanted))
        if source.get(name) != wanted.get(name)
    ]
    if differences:
        raise ValueError(f"{path}: cannot initialize from a different architecture: {'; '.join(differences)}")
    depth_net.load_state_dict(state["depth_net"])
    pose_net.load_state_dict(state["pose_net"])
    return {"path": str(path), "digest": state[DIGEST_KEY]}
