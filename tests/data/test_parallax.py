"""Parallax with rotation taken out, and `prepare video --every auto` built on it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vid2depth.cli import main
from vid2depth.data.format import read_split
from vid2depth.data.parallax import (
    TARGET_PARALLAX, choose_every, looks_hand_held, measure_motion, rotation_fit, rotation_residuals,
)
from vid2depth.data.synthetic import SynthSettings
from vid2depth.data.synthetic.dataset import render_sequence
from vid2depth.data.synthetic.trajectory import rotation_ry_rx_rz

K = np.array([[400.0, 0.0, 207.5], [0.0, 400.0, 63.5], [0.0, 0.0, 1.0]])


def _project(points: np.ndarray, T_b_a: np.ndarray) -> np.ndarray:
    """Pixels `(M, 2)` in camera b of points `(M, 3)` given in camera a."""
    p = (points @ T_b_a[:3, :3].T + T_b_a[:3, 3]) @ K.T
    return p[:, :2] / p[:, 2:]


def _scene(count: int = 200) -> np.ndarray:
    rng = np.random.default_rng(0)
    z = rng.uniform(5.0, 50.0, count)
    return np.stack([rng.uniform(-0.4, 0.4, count) * z, rng.uniform(-0.1, 0.1, count) * z, z], axis=1)


def _motion(yaw_deg: float, forward: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_ry_rx_rz(np.deg2rad([yaw_deg]), np.deg2rad([0.5]), np.deg2rad([-0.3]))[0]
    T[2, 3] = -forward  # the camera moves forward, so the points come closer
    return T


class TestRotationResiduals:
    def test_a_pure_rotation_leaves_nothing(self):
        points = _scene()
        residuals = rotation_residuals(_project(points, np.eye(4)), _project(points, _motion(2.0, 0.0)), K)
        assert residuals.max() < 1e-6

    def test_translation_is_left_and_grows_with_the_baseline(self):
        points = _scene()
        a = _project(points, np.eye(4))
        one, two = (float(np.median(rotation_residuals(a, _project(points, _motion(2.0, d)), K))) for d in (0.3, 0.6))
        # Forward motion d moves a pixel x from the centre by about x d / Z: ~2 px here, and twice that at 2 d.
        assert 0.5 < one < 5.0
        assert two == pytest.approx(2 * one, rel=0.15)

    def test_the_turn_is_the_rotations_image_motion(self):
        points = _scene()
        a = _project(points, np.eye(4))
        still = rotation_fit(a, _project(points, _motion(0.0, 0.0)), K)[1]
        # _motion's fixed 0.5 degree pitch and -0.3 roll, and a 2 degree yaw: about f * 2 degrees at the centre.
        yawed = rotation_fit(a, _project(points, _motion(2.0, 0.5)), K)[1]
        f = K[0, 0]
        assert f * np.deg2rad(0.5) * 0.8 < np.median(still) < f * np.deg2rad(0.7) * 1.2
        assert np.median(yawed) == pytest.approx(f * np.deg2rad(np.hypot(2.0, 0.5)), rel=0.15)

    def test_false_matches_do_not_bend_the_rotation(self):
        points = _scene()
        a, b = _project(points, np.eye(4)), _project(points, _motion(2.0, 0.0))
        b[:20] += np.random.default_rng(1).uniform(-40, 40, (20, 2))  # 10 % false matches
        assert np.median(rotation_residuals(a, b, K)) < 1e-6


class TestChooseEvery:
    def test_smallest_stride_that_reaches_the_target(self):
        target_px = TARGET_PARALLAX * 416  # 6.24
        assert choose_every({1: 0.9, 2: 1.5, 3: target_px, 4: 7.0}, 416) == 3
        assert choose_every({1: 7.0, 2: 8.0}, 416) == 1

    def test_none_enough_takes_the_largest_parallax(self):
        assert choose_every({1: 0.5, 2: 1.4, 3: 1.1}, 416) == 2

    def test_nothing_measured(self):
        with pytest.raises(ValueError, match="no frame pair"):
            choose_every({}, 416)


@pytest.fixture(scope="module")
def rides() -> dict[str, np.ndarray]:
    """The street world from a bike at 30 fps and from a car: 40 and 16 frames at 128x416."""
    return {motion: render_sequence(SynthSettings("street", motion, 128, 416), frames, seed=0).frames
            for motion, frames in (("bike", 40), ("drive", 16))}


def test_the_bike_needs_a_longer_stride_than_the_car(rides):
    bike, _, width = measure_motion(rides["bike"], SynthSettings("street", "bike", 128, 416).intrinsics(), pairs=3)
    drive, _, _ = measure_motion(rides["drive"], SynthSettings("street", "drive", 128, 416).intrinsics(), pairs=4)
    assert width == 416
    # The bike's image moves several pixels a frame, but hardly any of it is parallax.
    assert bike[1] < TARGET_PARALLAX * width <= drive[1]
    assert bike[6] > 2 * bike[1]
    assert choose_every(drive, width) == 1 and choose_every(bike, width) >= 3


def test_the_bike_looks_hand_held_and_the_car_does_not(rides):
    bike, bike_turn, width = measure_motion(rides["bike"], SynthSettings("street", "bike", 128, 416).intrinsics(), pairs=3)
    drive, drive_turn, _ = measure_motion(rides["drive"], SynthSettings("street", "drive", 128, 416).intrinsics(), pairs=4)
    assert looks_hand_held(bike, bike_turn, choose_every(bike, width))
    assert not looks_hand_held(drive, drive_turn, choose_every(drive, width))
    assert drive_turn[1] < 0.3 * drive[1] and bike_turn[3] > bike[3]


def test_prepare_video_every_auto_reports_the_stride_it_chose(rides, tmp_path: Path, capsys):
    folder = tmp_path / "ride"
    folder.mkdir()
    for index, frame in enumerate(rides["bike"][:24]):
        Image.fromarray(frame).save(folder / f"{index:04d}.png")
    out = tmp_path / "data"
    assert main(["prepare", "video", "--input", str(folder), "--out", str(out), "--every", "auto", "--hfov", "50.9",
                 "--height", "32", "--width", "104", "--workers", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    report = manifest["every_auto"]["ride"]
    every = report["every"]
    assert every >= 3 and report["parallax_px"]["1"] < report["target_px"] <= report["parallax_px"][str(every)]
    assert manifest["settings"]["every"] == "auto"
    # The ride turns more than its parallax moves the image: the manifest and the output say so.
    assert report["hand_held"] and report["turn_px"][str(every)] >= 0.5 * report["parallax_px"][str(every)]
    (note,) = [n for n in manifest["notes"] if "hand-held video" in n]
    assert "--hand-held" in note and f"--every {every}" in note
    assert f"note: {note}" in capsys.readouterr().out
    frame_ids = sorted(int(ref.frame_id) for ref in read_split(out, "train") + read_split(out, "val"))
    assert set(np.diff(frame_ids)) == {every}  # middle frames of consecutive examples, `every` source frames apart


def test_every_auto_is_video_only_and_refuses_fps(tmp_path: Path, capsys):
    for argv in (["kitti-raw", "--every", "auto"], ["video", "--every", "x", "--hfov", "50"]):
        with pytest.raises(SystemExit) as exit_info:  # argparse's usage error
            main(["prepare", *argv, "--input", str(tmp_path), "--out", str(tmp_path / "o")])
        assert exit_info.value.code == 2
    assert "expected a whole number or 'auto', got 'x'" in capsys.readouterr().err
    assert main(["prepare", "video", "--input", str(tmp_path), "--out", str(tmp_path / "o"), "--every", "auto",
                 "--fps", "5", "--hfov", "50"]) == 2
    err = capsys.readouterr().err
    assert "--every or --fps" in err and len(err.strip().splitlines()) == 1
