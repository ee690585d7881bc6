"""Fixtures of the training tests; the rendered corridor itself lives in `corridor_world`."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from corridor_world import write_corridor_dataset


@pytest.fixture(scope="session")
def corridor_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_corridor_dataset(tmp_path_factory.mktemp("corridor"), num_train=8, num_val=2)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny convolutions on two busy cores run several times faster on one thread than on two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
