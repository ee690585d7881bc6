"""torchrun / DistributedDataParallel plumbing.

The trainer runs unchanged under `torchrun`: it reads the standard environment variables that
torchrun sets (RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT), joins the process group
(NCCL on GPUs, gloo on CPU) and keeps every side effect — logging, validation, checkpoints — on
rank 0. Without those variables it is a single process and nothing here does anything.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the job."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that logs, validates and writes checkpoints."""
        return self.rank == 0


def env_dist_info() -> DistInfo:
    """Read torchrun's environment; a plain `python -m vid2depth train` gives one process."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistInfo()
    return DistInfo(
        rank=int(os.environ["RANK"]),
        local_rank=int(os.environ.get("LOCAL_RANK", os.environ["RANK"])),
        world_size=world_size,
    )


def init_distributed(device: torch.device) -> DistInfo:
    """Join the process group when launched by torchrun; return this process's place in it."""
    info = env_dist_info()
    if not info.enabled or dist.is_initialized():
        return info
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend=backend)
    return info


def device_for(info: DistInfo, requested: str) -> torch.device:
    """The device for this process: "auto" picks this rank's GPU where there is one, else the CPU.

    Under torchrun every process takes the GPU of its LOCAL_RANK; an explicit index there would
    put every process on one GPU (NCCL: "Duplicate GPU"), so it is refused.
    """
    if requested == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", info.local_rank % torch.cuda.device_count())
        return torch.device("cpu")
    device = torch.device(requested)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("train.device is 'cuda' but no CUDA device is available")
        count = torch.cuda.device_count()
        if device.index is None:
            device = torch.device("cuda", info.local_rank % count)
        elif info.enabled:
            raise ValueError(
                f"train.device={requested} would put all {info.world_size} torchrun processes on one GPU; "
                f"use train.device=cuda (or auto): each process takes the GPU of its LOCAL_RANK"
            )
        elif device.index >= count:
            raise ValueError(f"train.device={requested}, but this machine has {count} CUDA device(s)")
    return device


def barrier(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.barrier()


def broadcast_flag(flag: bool, info: DistInfo, device: torch.device) -> bool:
    """Rank 0's decision, shared with every rank (e.g. stop now)."""
    if not (info.enabled and dist.is_initialized()):
        return flag
    tensor = torch.tensor([1 if flag else 0], device=device)
    dist.broadcast(tensor, src=0)
    return bool(tensor.item())


def max_over_ranks(value: int, info: DistInfo, device: torch.device) -> int:
    """The largest of every rank's `value` (every rank gets the same answer)."""
    if not (info.enabled and dist.is_initialized()):
        return value
    tensor = torch.tensor([value], device=device)
    dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return int(tensor.item())


def any_rank(flags: torch.Tensor, info: DistInfo) -> list[bool]:
    """Per entry of the bool tensor `flags` (on this rank's device), True if it is True on any
    rank (e.g. a non-finite loss somewhere: all ranks skip). One read from the device."""
    if info.enabled and dist.is_initialized():
        flags = flags.to(torch.int32)  # MAX over bool is not reduced by every backend
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)
    return [bool(flag) for flag in flags.tolist()]


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
