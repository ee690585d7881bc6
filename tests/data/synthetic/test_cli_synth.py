"""`vid2depth synth` end to end on a tiny setting."""

from __future__ import annotations

import json

import numpy as np

from vid2depth.cli import main
from vid2depth.data.format import read_split
from vid2depth.data.synthetic import load_sequence


def test_synth_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "park"
    code = main(["synth", "--out", str(out), "--kind", "park", "--motion", "handheld", "--scenes", "1",
                 "--frames", "4", "--test-scenes", "1", "--seed", "3", "--height", "24", "--width", "48",
                 "--video", "--image-format", "png"])
    assert code == 0
    assert '"train": 2' in capsys.readouterr().out
    assert len(read_split(out, "train")) == 2 and len(read_split(out, "test")) == 2
    assert (out / "train_000" / "000001.png").is_file()
    assert (out / "sequences" / "test_000" / "video.mp4").is_file()
    sequence = load_sequence(out / "sequences" / "test_000")
    # The handheld default is the phone's 50.9 degree field of view.
    assert sequence.K[0, 0] == np.float64(24 / np.tan(np.deg2rad(50.9) / 2))


def test_synth_moving_objects(tmp_path):
    out = tmp_path / "street"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "3", "--test-scenes", "0",
                 "--height", "16", "--width", "48", "--moving-objects", "3"]) == 0
    assert load_sequence(out / "sequences" / "train_000").moving.any()


def test_synth_another_camera(tmp_path):
    out = tmp_path / "drive_with_the_bikes_camera"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "3", "--test-scenes", "0", "--height", "16",
                 "--width", "48", "--hfov", "50.9", "--camera-height", "1.3", "--camera-pitch", "-3"]) == 0
    written = json.loads((out / "manifest.json").read_text())["synthetic"]
    assert (written["motion"], written["hfov_deg"], written["camera_height"], written["camera_pitch_deg"]) == (
        "drive", 50.9, 1.3, -3.0)


def test_synth_errors_are_one_line(tmp_path, capsys):
    for extra, message in ((["--frames", "0"], "frames per scene"), (["--hfov", "-5"], "field of view"),
                           (["--frames", "2"], "frames per scene"), (["--width", "0"], "size"),
                           (["--moving-objects", "-1"], "moving objects"), (["--every", "0"], "frame stride"),
                           (["--kind", "park", "--moving-objects", "2"], "street"),
                           (["--camera-height", "-1"], "camera height")):
        code = main(["synth", "--out", str(tmp_path / "x"), "--scenes", "1", "--height", "16", "--width", "32",
                     *extra])
        err = capsys.readouterr().err
        assert code == 2 and "vid2depth synth: error:" in err and message in err
        assert len(err.strip().splitlines()) == 1
