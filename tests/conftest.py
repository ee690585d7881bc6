from collections.abc import Iterator

import pytest
import torch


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
