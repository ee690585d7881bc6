import os
from collections.abc import Iterator

import pytest
import torch


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (`make test` runs `-n auto`), each worker gets its share of the cores:
    torch's intra-op threads and, through OMP_NUM_THREADS, the subprocesses that tests start.
    Two workers with two threads each on two cores would wait for each other in every op."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        threads = max(1, cores // int(workers))
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))
        torch.set_num_threads(threads)


FIRST_MODULES = ("tests/test_fit_e2e.py",)
"""Modules that take minutes: they are collected first, so that under `make test` (one module per
worker, in collection order: `--dist loadfile --no-loadscope-reorder`) one worker starts on them
while the others share the rest."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    first = [item for item in items if item.nodeid.split("::")[0] in FIRST_MODULES]
    if first:
        ids = {item.nodeid for item in first}
        items[:] = first + [item for item in items if item.nodeid not in ids]


@pytest.fixture
def no_tf32() -> Iterator[None]:
    """No TF32 on CUDA for the duration of a test that compares a GPU with the CPU.

    On Ampere and newer GPUs cuDNN runs float32 convolutions in TF32 by default (10-bit mantissa,
    relative rounding error up to 2^-11 ~ 4.9e-4 per operand), which moves a DepthNet's outputs by
    ~4e-3, far beyond a float32 comparison's 1e-4 (tests/models/test_depth_net.py emulates it).
    The flags are global: they are put back afterwards.
    """
    flags = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = flags
