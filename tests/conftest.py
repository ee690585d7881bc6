import pytest
import torch


@pytest.fixture
def no_tf32():
    """Full float32 on CUDA for the duration of a test that compares a GPU with the CPU.

    On Ampere and newer GPUs cuDNN runs float32 convolutions in TF32 by default (10-bit mantissa,
    relative error ~5e-4 per product), which moves a DepthNet's outputs by ~4e-3, far beyond the
    1e-4 of a float32 comparison. The flags are global, so they are put back afterwards.
    """
    flags = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cuda.matmul.allow_tf32 = False
    yield
    torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = flags
