"""`vid2depth prepare` never mixes, overwrites or orphans data, and fails in one line (issue 14)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_video import frames, write_video

import vid2depth
import vid2depth.data.prepare as prepare_module
from vid2depth.cli import main

SMALL = ["--hfov", "60", "--height", "16", "--width", "32", "--workers", "1"]


def _prepare(clip: Path, out: Path, *extra: str) -> list[str]:
    return ["prepare", "video", "--input", str(clip), "--out", str(out), *SMALL, *extra]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def clip(tmp_path):
    return write_video(tmp_path / "walk.mp4", frames(8))


def test_rerun_with_other_settings_is_refused_unless_overwrite(clip, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(_prepare(clip, out)) == 0
    before = _tree(out)
    for change in (["--height", "8"], ["--num-frames", "4"], ["--seq-length", "4"]):
        assert main(_prepare(clip, out, *change)) == 2
        line = _one_error_line(capsys)
        assert "prepared with other settings" in line and "--overwrite" in line
        assert _tree(out) == before  # nothing touched
    assert main(_prepare(clip, out, "--height", "8", "--overwrite")) == 0
    assert "0 already complete" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["height"] == 8 and manifest["complete"]
    # Every listed example was rewritten at the new size.
    from vid2depth.data.format import read_split
    from PIL import Image

    for ref in read_split(out, "train"):
        assert Image.open(ref.image_path(out)).size == (3 * 32, 8)
    # The same settings again resume, whatever the worker count.
    assert main(_prepare(clip, out, "--height", "8", "--workers", "2")) == 0


def test_foreign_folder_is_refused_unless_overwrite(clip, tmp_path, capsys):
    synth = tmp_path / "synth"
    assert main(["synth", "--out", str(synth), "--scenes", "1", "--frames", "3", "--test-scenes", "0",
                 "--height", "16", "--width", "32"]) == 0
    before = _tree(synth)
    capsys.readouterr()
    assert main(_prepare(clip, synth)) == 2
    assert "holds a 'synthetic' dataset" in _one_error_line(capsys)
    assert _tree(synth) == before
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(_prepare(clip, other)) == 2
    assert "no manifest.json" in _one_error_line(capsys)
    assert main(_prepare(clip, other, "--overwrite")) == 0
    assert (other / "notes.txt").read_text() == "mine"


def test_failed_prepare_leaves_no_folder(tmp_path, capsys):
    not_a_video = tmp_path / "notes.mp4"
    not_a_video.write_text("not a video")
    out = tmp_path / "out"
    assert main(_prepare(not_a_video, out)) == 2
    assert "no 3-frame example could be made" in _one_error_line(capsys)
    assert not out.exists()


def test_missing_input_says_so(tmp_path, capsys):
    assert main(["prepare", "video", "--input", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "missing.mp4: input does not exist" in line and "focal length" not in line


def test_unwritable_output_is_one_line_before_work(clip, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(_prepare(clip, blocker / "out")) == 2
    line = _one_error_line(capsys)
    assert str(blocker / "out") in line and "is a file, not a folder" in line


def test_size_that_train_refuses_is_warned(clip, tmp_path, capsys):
    assert main(_prepare(clip, tmp_path / "o", "--height", "12", "--width", "36")) == 0
    err = capsys.readouterr().err
    assert "12x36" in err and "2^(loss.num_scales - 1) = 8" in err


def test_progress_lines_in_a_log(clip, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(prepare_module, "PROGRESS_INTERVAL_S", 0.0)
    assert main(_prepare(clip, tmp_path / "o")) == 0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("prepare walk:")]
    assert lines and lines[-1].startswith("prepare walk: 8/8 frames")


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(x) for x in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] not in "ZX"
    except (FileNotFoundError, IndexError):
        return False


def test_sigterm_stops_the_workers_and_a_rerun_completes_the_same_dataset(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    for i in range(4):
        write_video(videos / f"v{i}.mp4", frames(120, seed=i))
    env = {**os.environ, "PYTHONPATH": str(Path(vid2depth.__file__).parents[1]), "OMP_NUM_THREADS": "1"}

    def command(out: Path) -> list[str]:
        return [sys.executable, "-m", "vid2depth", "prepare", "video", "--input", str(videos), "--out", str(out),
                "--hfov", "60", "--height", "16", "--width", "32", "--workers", "2"]

    reference = tmp_path / "reference"
    subprocess.run(command(reference), env=env, check=True, capture_output=True, timeout=120)

    out = tmp_path / "out"
    process = subprocess.Popen(command(out), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not any(out.glob("*/*.jpg")):
        assert process.poll() is None, "prepare ended before any example was written"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    workers = _children(process.pid)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=30)
    assert process.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("vid2depth prepare: interrupted (SIGTERM")
    assert "Traceback" not in err
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in workers), "worker processes outlived prepare"
    written = _tree(out)
    assert len(written) < len(_tree(reference)), "the signal came after the work was done"
    # What a worker killed in the middle of a write leaves behind, in a stream folder that exists
    # (the two workers start two streams, and under load either may be the first to write).
    stale = next(out.glob("*/*.jpg")).parent / ".0000000001.jpg.k1ll3d.tmp"
    stale.write_bytes(b"partial")

    subprocess.run(command(out), env=env, check=True, capture_output=True, timeout=120)
    assert not stale.exists()
    done, expected = _tree(out), _tree(reference)
    manifest, expected_manifest = (json.loads(tree.pop("manifest.json")) for tree in (done, expected))
    assert done == expected  # every example and list byte for byte
    for key in ("examples_written", "examples_already_complete"):
        manifest["counts"].pop(key), expected_manifest["counts"].pop(key)
    assert manifest["input"] == expected_manifest["input"]
    assert manifest == expected_manifest
