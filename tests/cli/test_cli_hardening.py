"""Every command explains itself and reports unwritable outputs in one line (issue 14)."""

from __future__ import annotations

import argparse
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from eval_cli_checkpoint import write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import build_parser, main

README = Path(__file__).resolve().parents[2] / "README.md"


def _flags(parser: argparse.ArgumentParser, command: tuple[str, ...] = ()):
    """(command, action, required-by-group) for every optional flag of every (sub)command."""
    grouped = {id(a) for g in parser._mutually_exclusive_groups if g.required for a in g._group_actions}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _flags(sub, (*command, name))
        elif action.option_strings and not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            yield command, action, id(action) in grouped


def test_every_flag_has_help_that_shows_its_default():
    missing = []
    for command, action, in_required_group in _flags(build_parser()):
        text = action.help or ""
        says_default = "default" in text.lower() or action.required or in_required_group or action.nargs == 0
        if not text or not says_default:
            missing.append(f"{' '.join(command)} {action.option_strings[0]}: {text!r}")
    assert not missing, missing


def test_the_parser_is_built_without_the_heavy_libraries():
    """`vid2depth --help`, `--version` and a bad flag answer at once: building every command's
    parser imports none of torch, the renderer's scipy, matplotlib or the video decoder (those
    took 5-9 s on 2 cores of an AMD EPYC Zen 3 before their names moved to vid2depth.choices)."""
    heavy = ("torch", "scipy", "matplotlib", "av", "onnx", "onnxruntime")
    code = ("import sys; from vid2depth.cli import build_parser; build_parser(); "
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def test_demo_help_states_the_measured_duration(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    minutes = int(re.search(r"about (\d+)\s+minutes in all", " ".join(capsys.readouterr().out.split())).group(1))
    measured = re.search(r"(\d+) min (\d+) s in all", README.read_text())
    assert minutes == round((int(measured.group(1)) * 60 + int(measured.group(2))) / 60)


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_written_files_follow_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        out = tmp_path / "data"
        assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "3", "--test-scenes", "0",
                     "--height", "16", "--width", "32"]) == 0
    finally:
        os.umask(old)
    for name in ("manifest.json", "train.txt", "train_000/000001.jpg", "train_000/000001_cam.txt"):
        assert stat.S_IMODE((out / name).stat().st_mode) == 0o666 & ~mask, name


def test_unwritable_outputs_are_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    checkpoint = write_tiny_checkpoint(tmp_path / "tiny.pt")
    commands = {
        "synth": ["synth", "--out", str(blocker / "o"), "--scenes", "1", "--frames", "3"],
        "export": ["export", "--checkpoint", str(checkpoint), "--out", str(blocker / "o")],
        "demo": ["demo", "--out", str(blocker / "o")],
    }
    for name, argv in commands.items():
        assert main(argv) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"vid2depth {name}: error: {blocker / 'o'}: --out cannot be made")


def test_os_errors_are_one_line_naming_the_path(tmp_path, capsys, monkeypatch):
    """A disk that fills up while writing: no traceback, the file named."""
    import errno

    import vid2depth.fileio as fileio

    def full(fd, mode):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fileio.os, "fchmod", full)
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "3", "--height", "16", "--width", "32"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"vid2depth synth: error: {out / 'manifest.json'}: No space left on device"]


def test_export_out_and_its_older_name(tmp_path):
    checkpoint = write_tiny_checkpoint(tmp_path / "tiny.pt")
    assert main(["export", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "a")]) == 0
    assert main(["export", "--checkpoint", str(checkpoint), "--onnx", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "depth_net.onnx").is_file() and (tmp_path / "b" / "pose_net.onnx").is_file()


def test_synth_warns_of_a_size_that_train_refuses(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "d"), "--scenes", "1", "--frames", "3", "--test-scenes", "0",
                 "--height", "20", "--width", "36"]) == 0
    err = capsys.readouterr().err
    assert "20x36" in err and "2^(loss.num_scales - 1) = 8" in err and "--set loss.num_scales" in err
