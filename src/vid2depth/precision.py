"""Which floating-point precision the networks run in: one policy for every command.

"fp32" runs everything in float32. "bf16" runs the two networks in bfloat16 (under autocast in
training, so that the weights and the optimizer stay float32; with bfloat16 weights at
inference); the geometry, SSIM, ICP and the loss reductions always run in float32. "auto"
picks bf16 where the hardware runs it natively and fp32 elsewhere:

- CUDA: compute capability 8.0 or newer (A100, H100, RTX 30xx and later); older cards (V100,
  T4) only emulate bfloat16, slower than float32.
- CPU: the AMX-BF16 or AVX512-BF16 instructions, read from the flags of /proc/cpuinfo; fp32
  wherever that cannot tell (other systems, other architectures).

The environment variable `VID2DEPTH_CPU_BF16` overrides what the CPU's flags say: "0" makes a
CPU with bfloat16 instructions behave, for precision, like one without (`auto` = fp32 there, and
an explicit bf16 warns that it is emulated), so that a bf16 machine can run the fp32 path of every
`auto` command and test; "1" treats any CPU as having them (`auto` = bf16 even where PyTorch only
emulates it, slowly). Unset or empty: the flags decide. Any other value is an error.
"""

from __future__ import annotations

import copy
import functools
import os
import platform
import warnings
from contextlib import AbstractContextManager
from pathlib import Path

import torch
from torch import nn

from vid2depth.config import PRECISIONS

RESOLVED: tuple[str, ...] = ("fp32", "bf16")
CPU_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
CPUINFO = Path("/proc/cpuinfo")
CPU_BF16_ENV = "VID2DEPTH_CPU_BF16"
"""The environment variable that overrides the CPU's bfloat16 flags: "0" (none) or "1" (native)."""
_warned: set[str] = set()


def cpu_flags(cpuinfo: str) -> frozenset[str]:
    """The feature flags of the first processor in the text of /proc/cpuinfo (x86 Linux)."""
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "flags":
            return frozenset(value.split())
    return frozenset()


def cpu_bf16_override() -> bool | None:
    """What `VID2DEPTH_CPU_BF16` says of this CPU's bfloat16: True ("1"), False ("0") or None (unset).

    Raises:
        ValueError: for any other value, naming the variable and the value.
    """
    value = os.environ.get(CPU_BF16_ENV, "").strip()
    if value == "":
        return None
    if value not in ("0", "1"):
        raise ValueError(f"{CPU_BF16_ENV} must be 0 (no native bfloat16) or 1 (native), got {value!r}")
    return value == "1"


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU has bfloat16 matrix instructions (AMX-BF16 or AVX512-BF16), unless
    `VID2DEPTH_CPU_BF16` says otherwise."""
    override = cpu_bf16_override()
    return _cpu_flags_have_bf16() if override is None else override


@functools.cache
def _cpu_flags_have_bf16() -> bool:
    try:
        text = CPUINFO.read_text()
    except OSError:
        return False
    return bool(cpu_flags(text) & CPU_BF16_FLAGS)


def instruction_set(flags: frozenset[str]) -> str:
    """The widest vector and matrix extensions among x86 `flags`, for reports: e.g. "AVX2",
    "AVX-512", "AVX-512 + AVX512-BF16", "AVX-512 + AMX-BF16"; "" when none of them is there."""
    if "avx512f" in flags:
        names = ["AVX-512"]
        names += [label for flag, label in (("avx512_bf16", "AVX512-BF16"), ("amx_bf16", "AMX-BF16")) if flag in flags]
        return " + ".join(names)
    return "AVX2" if "avx2" in flags else "AVX" if "avx" in flags else ""


def cpu_description() -> str:
    """This CPU for a report: its model name, its instruction set and whether it runs bfloat16
    natively, e.g. "AMD EPYC (AVX2, no native bf16)"; the override of `VID2DEPTH_CPU_BF16` is named."""
    try:
        text = CPUINFO.read_text()
    except OSError:
        text = ""
    model = next((line.partition(":")[2].strip() for line in text.splitlines()
                  if line.partition(":")[0].strip() == "model name"), "") or platform.processor() or platform.machine()
    flags = cpu_flags(text)
    parts = [instruction_set(flags) or platform.machine(), "native bf16" if flags & CPU_BF16_FLAGS else "no native bf16"]
    override = cpu_bf16_override()
    if override is not None:
        parts.append(f"{CPU_BF16_ENV}={int(override)}")
    return f"{model} ({', '.join(parts)})"


def cuda_has_fast_bf16(device: torch.device) -> bool:
    """Whether a CUDA device runs bfloat16 natively (compute capability >= 8.0, Ampere on)."""
    return torch.cuda.get_device_capability(device) >= (8, 0)


def has_fast_bf16(device: torch.device) -> bool:
    if device.type == "cuda":
        return cuda_has_fast_bf16(device)
    if device.type == "cpu":
        return cpu_has_fast_bf16()
    return False


CPU_BF16_MIN_TRAIN_SIZE = 65
"""Training frames must be at least this tall or wide for bf16 on the CPU. Both networks end with
a 3x3 stride-2 conv on features of `ceil(H / 64) x ceil(W / 64)`; at 1x1 (frames of at most 64x64)
the CPU bfloat16 backward of that conv returns non-finite weight gradients for some inputs
(PyTorch 2.13 CPU build: 18 of 50 random trials at 1x1, none at 1x2 or larger; 3x3 stride-1
and transposed convs were unaffected), so every step of such a run would be skipped."""


def _bf16_trains_at(frame_size: tuple[int, int] | None, device: torch.device) -> bool:
    return frame_size is None or device.type != "cpu" or max(frame_size) >= CPU_BF16_MIN_TRAIN_SIZE


def resolve_precision(
    requested: str, device: str | torch.device, frame_size: tuple[int, int] | None = None
) -> str:
    """"fp32" or "bf16" for `requested` ("auto", "fp32" or "bf16") on `device`.

    Args:
        frame_size: `(height, width)` of training frames, where the precision is for training:
            "auto" then also takes fp32 for CPU frames too small for bf16's conv backward (see
            `CPU_BF16_MIN_TRAIN_SIZE`).

    An explicit "bf16" where the hardware only emulates it, or at such a frame size, is honoured,
    with one warning.

    Raises:
        ValueError: for an unknown precision.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {requested!r}")
    device = torch.device(device)
    if requested == "fp32":
        return "fp32"
    fast = has_fast_bf16(device)
    trains = _bf16_trains_at(frame_size, device)
    if requested == "auto":
        return "bf16" if fast and trains else "fp32"
    if not trains and "small frames" not in _warned:
        _warned.add("small frames")
        warnings.warn(
            f"precision bf16 on {frame_size[0]}x{frame_size[1]} CPU frames: the CPU's bfloat16 conv "
            f"backward gives non-finite gradients at this size (frames need a side of at least "
            f"{CPU_BF16_MIN_TRAIN_SIZE} px; precision auto picks fp32 here)",
            RuntimeWarning,
            stacklevel=2,
        )
    if not fast and device.type not in _warned:
        _warned.add(device.type)
        warnings.warn(
            f"precision bf16 on a {device.type} device without native bfloat16 support: it is emulated "
            "and may be slower than fp32 (precision auto picks fp32 here)",
            RuntimeWarning,
            stacklevel=2,
        )
    return "bf16"


def autocast(precision: str, device: torch.device) -> AbstractContextManager:
    """The autocast region for the networks in training: bfloat16 for "bf16", off for "fp32"."""
    if precision not in RESOLVED:
        raise ValueError(f"resolve the precision first: expected one of {RESOLVED}, got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


class InferenceNet(nn.Module):
    """A trained network prepared for inference in one precision.

    An eval-mode copy in channels_last memory format (faster on CPU in both precisions), with
    bfloat16 weights for "bf16" (faster than autocast, which converts the weights at every call:
    measured 21 vs 28 ms per 128x416 image). Inputs are converted on the way in; floating outputs
    come back as float32, a tensor or a list of tensors as the wrapped network returns them.
    """

    def __init__(self, net: nn.Module, precision: str) -> None:
        super().__init__()
        if precision not in RESOLVED:
            raise ValueError(f"resolve the precision first: expected one of {RESOLVED}, got {precision!r}")
        self.precision = precision
        self.dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        self.net = copy.deepcopy(net).eval().to(dtype=self.dtype, memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor | list[torch.Tensor]:
        out = self.net(x.to(self.dtype).contiguous(memory_format=torch.channels_last))
        if isinstance(out, torch.Tensor):
            return out.float()
        return [o.float() for o in out]


def for_inference(
    depth_net: nn.Module, pose_net: nn.Module, requested: str, device: str | torch.device
) -> tuple[InferenceNet, InferenceNet, str]:
    """Both networks as `InferenceNet`s in the precision `requested` resolves to on `device`.

    Returns:
        `(depth_net, pose_net, resolved_precision)`.
    """
    precision = resolve_precision(requested, device)
    return InferenceNet(depth_net, precision), InferenceNet(pose_net, precision), precision
