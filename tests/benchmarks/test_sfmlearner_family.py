"""benchmarks/sfmlearner_family.py without SfmLearner-Pytorch itself (not in this repository): its
data format, the conversion of its pose network's motions, and its refusals."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import pytest
import torch
from bench_module import load_benchmark
from PIL import Image

from vid2depth.data.format import ExampleRef, write_example, write_split
from vid2depth.eval.infer import snippet_poses
from vid2depth.eval.pose import invert_rigid
from vid2depth.geometry.pose import pose_vec_to_mat


@pytest.fixture(scope="module")
def sfm():
    return load_benchmark("sfmlearner_family")


def _poses(count: int, seed: int) -> np.ndarray:
    """Camera-to-world poses of a drive that turns and climbs a little."""
    rng = np.random.default_rng(seed)
    steps = [pose_vec_to_mat(torch.tensor([[*rng.normal(0, 0.05, 2), 1.0, *rng.normal(0, 0.02, 3)]],
                                          dtype=torch.float64))[0].numpy() for _ in range(count - 1)]
    poses = [np.eye(4)]
    for step in steps:
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def test_motions_from_the_middle_frame_become_the_snippets_poses(sfm):
    # SfmLearner's pose network returns T_ref<-tgt for the frames before and after the middle
    # one; the exact ones must give the exact snippet poses, as our motions chained do.
    poses = _poses(7, 0)
    starts = range(5)
    from_middle = np.stack([[invert_rigid(poses[s]) @ poses[s + 1], invert_rigid(poses[s + 2]) @ poses[s + 1]]
                            for s in starts])
    ours = np.stack([[invert_rigid(poses[s + k]) @ poses[s + k + 1] for k in range(2)] for s in starts])
    got = sfm.snippet_poses_from_target_motions(from_middle)
    assert got.shape == (5, 3, 4, 4)
    np.testing.assert_allclose(got, snippet_poses(ours), atol=1e-12)
    np.testing.assert_allclose(got[:, 0], np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(got[2, 2], invert_rigid(poses[2]) @ poses[4], atol=1e-12)


def test_scenes_are_written_frame_by_frame_from_the_prepared_strips(sfm, tmp_path):
    root = tmp_path / "eval_000"
    K = np.array([[50.0, 0, 11.5], [0, 50.0, 3.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    frames = [np.kron(rng.integers(0, 256, (2, 3, 3)), np.ones((4, 8, 1))).astype(np.uint8) for _ in range(5)]
    refs = {}
    for scene in ("train_000", "val_000"):
        refs[scene] = []
        for middle in range(1, 4):
            ref = ExampleRef(scene, f"{middle:06d}")
            write_example(root, ref, frames[middle - 1 : middle + 2], K, image_format="jpg")
            refs[scene].append(ref)
    write_split(root, "train", refs["train_000"])
    write_split(root, "val", refs["val_000"])
    splits = sfm.write_sequential(tmp_path / "out", [root])
    assert splits == {"train": ["eval_000_train_000"], "val": ["eval_000_val_000"]}
    assert (tmp_path / "out" / "train.txt").read_text() == "eval_000_train_000\n"
    folder = tmp_path / "out" / "eval_000_train_000"
    written = sorted(folder.glob("*.jpg"))
    assert [p.name for p in written] == [f"{i:07d}.jpg" for i in range(5)]
    # The pixels our trainer reads: the decoded strips' thirds (frame 0 and 4 from the strips'
    # ends, the rest from their middles), re-encoded at quality 100 without chroma subsampling.
    strips = [np.asarray(Image.open(root / "train_000" / f"{m:06d}.jpg").convert("RGB"), np.int16) for m in (1, 2, 3)]
    expected = [strips[0][:, :24], *(strip[:, 24:48] for strip in strips), strips[-1][:, 48:]]
    for index, path in enumerate(written):
        assert np.abs(np.asarray(Image.open(path), np.int16) - expected[index]).max() <= 3, index
    assert np.median(np.abs(expected[2] - frames[2])) <= 3  # and they are the frames, up to the first JPEG
    np.testing.assert_allclose(np.loadtxt(folder / "cam.txt"), K)


def test_refusals_name_what_is_wrong(sfm, tmp_path, capsys):
    with pytest.raises(SystemExit):
        sfm.main(["--sfmlearner", str(tmp_path), "--budget", "10"])
    assert "not a clone of SfmLearner-Pytorch" in capsys.readouterr().err
    (tmp_path / "models").mkdir()
    (tmp_path / "train.py").write_text("")
    (tmp_path / "models" / "PoseExpNet.py").write_text("")
    with pytest.raises(SystemExit):
        sfm.main(["--sfmlearner", str(tmp_path), "--budget", "0"])
    assert "--budget must be > 0" in capsys.readouterr().err


def _fake_clone(root, body: str):
    """A stand-in for SfmLearner-Pytorch's train.py (the real one is not in this repository)."""
    (root / "models").mkdir(parents=True)
    (root / "models" / "PoseExpNet.py").write_text("")
    (root / "train.py").write_text(body)
    return root


def _args(tmp_path, clone, budget):
    try:  # the runs get a pseudo-terminal; a machine without them cannot run SfmLearner's logger either
        for end in os.openpty():
            os.close(end)
    except OSError as error:
        pytest.skip(f"no pseudo-terminal here: {error}")
    return argparse.Namespace(out=tmp_path / "out", python=sys.executable, sfmlearner=clone, budget=budget, jobs=2)


def test_a_run_is_stopped_at_its_budget_and_counted(sfm, tmp_path):
    # Like the real one: it needs a terminal, saves per epoch, logs a row per step, runs on.
    clone = _fake_clone(tmp_path / "clone", """
import os, sys, time
from pathlib import Path
assert os.isatty(sys.stdout.fileno()) and os.get_terminal_size().lines == 50
folder = Path("checkpoints/data,100000epochs/12-25-10:00")
folder.mkdir(parents=True)
(folder / "progress_log_full.csv").write_text("train_loss\\n" + "0.1\\n" * 250)
(folder / "exp_pose_checkpoint.pth.tar").write_text("")
print("epoch", flush=True)
time.sleep(60)
""")
    started = time.monotonic()
    record = sfm.train(_args(tmp_path, clone, 3.0), tmp_path / "data", seed=4)
    assert time.monotonic() - started < 30
    assert record["steps"] == 250 and record["checkpointed_steps"] == 200 and record["seed"] == 4
    assert record["threads"] >= 1 and 3.0 <= record["train_s"] < 30
    assert b"epoch" in (tmp_path / "out" / "sfmlearner" / "seed4" / "train.log").read_bytes()
    # Done once: a second call reads its record and trains nothing.
    assert sfm.train(_args(tmp_path, clone, 3.0), tmp_path / "data", seed=4) == record


def test_a_run_that_fails_names_its_log(sfm, tmp_path):
    clone = _fake_clone(tmp_path / "clone", "import sys; print('no data'); sys.exit(3)\n")
    with pytest.raises(RuntimeError, match=r"seed0/train.log: SfmLearner's train.py failed \(exit 3\)"):
        sfm.train(_args(tmp_path, clone, 30.0), tmp_path / "data", seed=0)
    clone = _fake_clone(tmp_path / "other", "print('nothing saved')\n")
    with pytest.raises(RuntimeError, match="saved no checkpoint"):
        sfm.train(_args(tmp_path, clone, 30.0), tmp_path / "data", seed=1)


def test_examples_that_are_not_neighbouring_frames_are_refused(sfm, tmp_path):
    root = tmp_path / "eval_000"
    K = np.array([[50.0, 0, 11.5], [0, 50.0, 3.5], [0, 0, 1]])
    frames = [np.full((8, 24, 3), 40 * i, np.uint8) for i in range(3)]
    refs = [ExampleRef("train_000", name) for name in ("000001", "000003")]  # a stride of 2
    for ref in refs:
        write_example(root, ref, frames, K, image_format="jpg")
    write_split(root, "train", refs)
    write_split(root, "val", refs[:1])
    with pytest.raises(ValueError, match="train_000: the examples are not consecutive frames"):
        sfm.write_sequential(tmp_path / "out", [root])
