"""Runs `vid2depth train` in a child process for the kill/resume and SIGTERM tests.

Usage: python run_training.py DATA RUN STEP_DELAY_S [--resume] [extra CLI args...]

Each step is followed by a sleep of STEP_DELAY_S seconds so that a test can reliably signal the
process between two checkpoints; the sleep changes only timing, never what is computed.
"""

from __future__ import annotations

import sys
import time

import torch

import vid2depth.training.trainer as trainer
from vid2depth.cli import main

# Run as a script, so this folder is on sys.path.
from corridor_world import HEIGHT, WIDTH

TINY_ARGS = [
    "--height", str(HEIGHT),
    "--width", str(WIDTH),
    "--width-mult", "0.125",
    "--icp-weight", "0",
    "--batch-size", "2",
    "--num-workers", "0",
    "--device", "cpu",
    "--deterministic",
    "--set", "train.log_every=1",
    "--set", "train.image_log_every=0",
    "--set", "train.checkpoint_every=2",
]  # fmt: skip


def slowed(step):
    delay = float(sys.argv[3])

    def wrapper(*args, **kwargs):
        outcome = step(*args, **kwargs)
        time.sleep(delay)
        return outcome

    return wrapper


if __name__ == "__main__":
    data, run, _, *rest = sys.argv[1:]
    torch.set_num_threads(1)  # as the in-process tests (the one_thread fixture in conftest.py)
    trainer.train_step = slowed(trainer.train_step)
    sys.exit(main(["train", "--data", data, "--out", run, *TINY_ARGS, *rest]))
