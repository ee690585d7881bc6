"""torchrun with DistributedDataParallel on CPU (gloo): two processes train like one.

Two processes with 2 examples each must take the same steps as one process with the whole batch
of 4: the data order is sharded batch by batch and DDP averages the gradients. Batch norm is off
in these runs because each process normalises with the statistics of its own share (SyncBatchNorm
has no CPU kernel); everything else, the 3D loss included, is the real training step.

Tolerance: float32 sums in a different order (two half-batch means averaged vs one mean) differ
in the last bits, and Adam divides by the gradient's running size, so a parameter whose gradient
is near zero can move by up to lr per step either way. Four steps at lr 2e-4 therefore bound any
difference by about 8e-4, the bound on the largest difference; what tells a correct DDP step
from a wrong one (unaveraged gradients, a wrong shard) is that nearly all parameters agree to 1e-6.

Measured over train.seed 0-4 (AMD EPYC Zen 3, AVX2, fp32): largest difference 1.6e-4, 1.5e-5,
2.1e-7, 3.4e-6, 5.7e-7 (5x inside 8e-4; seed 0's was within 22 % of the earlier bound of 2e-4);
share of parameters that differ by more than 1e-6: 0.12 %, 0.001 %, 0, 0.002 %, 0 (8x inside the
1 % allowed, which a wrong step misses by far: it moves nearly every parameter).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from corridor_world import HEIGHT, WIDTH

from vid2depth.training.checkpoint import load_checkpoint
from vid2depth.training.distributed import DistInfo, device_for

ARGS = [
    "--height", str(HEIGHT),
    "--width", str(WIDTH),
    "--width-mult", "0.125",
    "--batch-size", "4",
    "--num-workers", "0",
    "--device", "cpu",
    "--icp-weight", "0.1",
    "--set", "model.batch_norm=false",
    "--set", "model.pose_norm=none",
    "--set", "model.pose_width=0.125",
    "--set", "train.log_every=1",
    "--set", "train.image_log_every=0",
    # The tolerance below is argued for float32 sums in another order; bf16 (auto's pick on this
    # CPU) rounds each share's activations differently, which moves weights by ~7e-4 in 4 steps.
    "--precision", "fp32",
]  # fmt: skip


def _train(data: Path, out: Path, processes: int, *extra: str) -> None:
    command = ["-m", "vid2depth", "train", "--data", str(data), "--out", str(out), *ARGS, *extra]
    if processes > 1:
        launcher = ["-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}"]
        command = launcher + command
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, *command], capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]


def _weights(run: Path) -> dict[str, torch.Tensor]:
    state = load_checkpoint(run / "checkpoints" / "last.pt")
    assert state["step"] == 4
    return {f"{net}.{k}": v.float() for net in ("depth_net", "pose_net") for k, v in state[net].items()}


def _assert_close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    diffs = torch.cat([(a[k] - b[k]).abs().flatten() for k in a])
    assert diffs.max() < 8e-4, f"largest difference {diffs.max():.3g}"
    differ = (diffs >= 1e-6).float().mean()
    assert differ < 0.01, f"{differ:.2%} of the parameters differ by 1e-6 or more"


@pytest.fixture(scope="module")
def single_run(corridor_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("single") / "run"
    _train(corridor_root, out, 1, "--max-steps", "4")
    return out


def test_two_processes_match_one_on_the_same_global_batch(corridor_root: Path, single_run: Path, tmp_path: Path) -> None:
    _train(corridor_root, tmp_path / "ddp", 2, "--max-steps", "4")
    _assert_close(_weights(tmp_path / "ddp"), _weights(single_run))
    # Only rank 0 writes: the same logs as one process (one line per validation, not two), and
    # no temporary files left behind.
    lines = (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == len((single_run / "metrics.jsonl").read_text().splitlines()) == 2
    assert not [p for p in (tmp_path / "ddp" / "checkpoints").iterdir() if p.suffix == ".tmp"]


def test_resume_under_torchrun(corridor_root: Path, single_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    _train(corridor_root, out, 2, "--max-steps", "2")
    assert load_checkpoint(out / "checkpoints" / "last.pt")["step"] == 2
    _train(corridor_root, out, 2, "--max-steps", "4", "--resume")
    _assert_close(_weights(out), _weights(single_run))


def test_batch_must_split_evenly(corridor_root: Path, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
               "-m", "vid2depth", "train", "--data", str(corridor_root), "--out", str(tmp_path / "r"), *ARGS,
               "--batch-size", "3", "--max-steps", "1"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert result.returncode != 0
    assert "divisible by the number of processes" in result.stderr


class TestDeviceFor:
    """Which device a process trains on (GPUs faked: the CUDA calls are monkeypatched)."""

    @pytest.fixture
    def four_gpus(self, monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)

    RANK_5 = DistInfo(rank=5, local_rank=1, world_size=8)

    @pytest.mark.usefixtures("four_gpus")
    @pytest.mark.parametrize("requested", ["auto", "cuda"])
    def test_torchrun_takes_the_local_rank(self, requested: str) -> None:
        assert device_for(self.RANK_5, requested) == torch.device("cuda", 1)

    @pytest.mark.usefixtures("four_gpus")
    def test_torchrun_refuses_an_explicit_index(self) -> None:
        with pytest.raises(ValueError, match=r"train.device=cuda:0 would put all 8 torchrun processes on one GPU"):
            device_for(self.RANK_5, "cuda:0")

    @pytest.mark.usefixtures("four_gpus")
    def test_one_process_keeps_its_index(self) -> None:
        assert device_for(DistInfo(), "cuda:3") == torch.device("cuda", 3)
        assert device_for(DistInfo(), "cuda") == torch.device("cuda", 0)
        with pytest.raises(ValueError, match="cuda:4, but this machine has 4 CUDA device"):
            device_for(DistInfo(), "cuda:4")

    def test_cpu(self) -> None:
        assert device_for(self.RANK_5, "cpu") == torch.device("cpu")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_device_for_local_rank() -> None:
    info = DistInfo(rank=1, local_rank=1, world_size=2)
    assert device_for(info, "cuda") == torch.device("cuda", 1 % torch.cuda.device_count())
    with pytest.raises(ValueError, match="LOCAL_RANK"):
        device_for(info, "cuda:0")
