"""A tiny random-weight checkpoint for the end-to-end tests of evaluate, infer and export."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vid2depth.config import Config
from vid2depth.models import build_models
from vid2depth.training.checkpoint import save_checkpoint

HEIGHT, WIDTH = 32, 64


def write_tiny_checkpoint(
    path: Path, num_frames: int = 3, seed: int = 0, train_intrinsics=None, pose_input: str = "stack",
    model: dict | None = None,
) -> Path:
    """A checkpoint of random weights; without `train_intrinsics` (3x3) it is one of before they were stored.
    `model`: more fields of the model config; a learned camera's head and a learned mount are set
    off their start."""
    torch.manual_seed(seed)
    config = Config.from_dict(
        {
            "data": {"height": HEIGHT, "width": WIDTH, "num_frames": num_frames},
            "model": {"num_frames": num_frames, "width": 0.25, "pose_input": pose_input, **(model or {})},
        }
    )
    depth_net, pose_net = build_models(config.model)
    if pose_net.intrinsics is not None:
        for parameter in pose_net.intrinsics.parameters():
            torch.nn.init.normal_(parameter, std=1.0)
    if pose_net.mount is not None:
        with torch.no_grad():
            pose_net.mount.copy_(torch.tensor([0.03, -0.02]))
    state = {"config": config.to_dict(), "depth_net": depth_net.state_dict(), "pose_net": pose_net.state_dict()}
    if train_intrinsics is not None:
        state["train_intrinsics"] = [[float(x) for x in row] for row in train_intrinsics]
    return save_checkpoint(path, state)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Imported by the test modules: tiny networks gain nothing from intra-op threads, and on a
    shared, busy CPU the threads of one op wait for each other."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
