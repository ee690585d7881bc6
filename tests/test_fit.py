"""`vid2depth fit`: its choices, hand-computed, and its refusals of bad input (fast tests).

The end-to-end runs on synthetic videos are in test_fit_e2e.py.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import HAND_HELD, VEHICLE
from vid2depth.fit import (
    CPU_FRAME_PIXELS,
    FitSettings,
    camera_warnings,
    choose_frame_size,
    choose_recipe,
    fit_config,
    input_names,
    resumed_settings,
    score_depth,
    use_crops,
    _full_frame_intrinsics,
)


def test_frame_size_keeps_the_aspect_at_the_pixel_budget():
    # 16:9 on a CPU: sqrt(13312 * 9 / 16) = 86.5 rows, 153.8 columns; of 80|88 x 152|160, 88x152 is
    # 2.9 % off the aspect with 0.5 % more pixels (the others are 1.3 %/13 %, 2.3 %/5.8 %, 6.9 %/8.7 %).
    assert choose_frame_size(720, 1280, "cpu", crops=False) == (88, 152)
    # KITTI's 1242x375: sqrt(13312 / 3.312) = 63.4 -> 64, 63.4 * 3.312 = 209.9 -> 208: the demo's size.
    assert choose_frame_size(375, 1242, "cpu", crops=False) == (64, 208)
    # A GPU has 4x the pixels: 16:9 -> 173.0 rows, 307.6 columns -> 176x312 (0.3 % off the aspect).
    assert choose_frame_size(720, 1280, "cuda", crops=False) == (176, 312)
    # Crops are at the training aspect 208/64 whatever the video's.
    assert choose_frame_size(720, 1280, "cpu", crops=True) == (64, 208)
    # 4:3: sqrt(13312 * 3 / 4) = 99.9 rows, 133.2 columns; 96x128 is exactly 4:3 with 8 % fewer pixels.
    assert choose_frame_size(480, 640, "cpu", crops=False) == (96, 128)
    assert choose_frame_size(720, 1280, "cuda:1", crops=True) == (128, 416)
    # Never more pixels than the input: 72x128 stays 72x128, a 120x160 crop source gives 48x160.
    assert choose_frame_size(72, 128, "cpu", crops=False) == (72, 128)
    assert choose_frame_size(120, 160, "cpu", crops=True) == (48, 160)
    for h, w in ((720, 1280), (1080, 1920), (480, 640), (1920, 1080)):
        fh, fw = choose_frame_size(h, w, "cpu", crops=False)
        assert fh % 8 == 0 and fw % 8 == 0
        assert abs(fh * fw / CPU_FRAME_PIXELS - 1) < 0.1
        assert abs((fw / fh) / (w / h) - 1) < 0.035


def test_crops_only_for_known_cameras_and_tall_frames():
    assert use_crops(720, 1280, intrinsics_known=True)  # 1.78 * 1.15 < 3.25
    assert not use_crops(720, 1280, intrinsics_known=False)  # one learned camera cannot fit three crops
    assert not use_crops(375, 1242, intrinsics_known=True)  # KITTI is trained whole
    assert not use_crops(300, 900, intrinsics_known=True)  # 3.0 * 1.15 > 3.25: close to the aspect


def _report(every, turn, parallax, hand_held):
    return {"every": every, "turn_px": {str(every): turn}, "parallax_px": {str(every): parallax},
            "hand_held": hand_held}


def test_recipe_follows_the_measured_motion():
    recipe, why = choose_recipe({"car/video": _report(1, 0.9, 7.7, False)})
    assert recipe == "vehicle" and "0.9 px" in why and "7.7 px" in why
    recipe, why = choose_recipe({"car/a": _report(1, 0.9, 7.7, False), "bike/b": _report(3, 11.1, 7.4, True)})
    assert recipe == "hand-held" and "11.1 px" in why
    assert choose_recipe({})[0] == "vehicle"


def test_a_learned_camera_that_hardly_turns_is_warned_of():
    # A learned camera on a drive only: a hand-held camera's turns determine the focal length, a
    # given camera needs no warning, and an unmeasured motion (a fixed --every) says nothing.
    car, bike = {"car/video": _report(1, 0.9, 7.7, False)}, {"bike/video": _report(3, 11.1, 7.4, True)}
    (warning,) = camera_warnings({"learn_intrinsics": True}, car)
    assert "focal length" in warning and "--hfov" in warning
    assert camera_warnings({"learn_intrinsics": True}, {**car, **bike}) == []
    assert camera_warnings({"learn_intrinsics": False}, car) == []
    assert camera_warnings({"learn_intrinsics": True}, {}) == []


def test_input_names_are_distinct():
    assert input_names([Path("a/ride.mp4"), Path("b/ride.mp4"), Path("frames")]) == ["ride", "ride_2", "frames"]


def _record(recipe="hand-held", learn=True, crops="none"):
    return {"data_roots": ["/data/x"], "choices": {
        "device": "cpu", "height": 88, "width": 152, "width_mult": 0.25, "learn_intrinsics": learn,
        "recipe": recipe, "crops": crops, "input_size": [720, 1280], "intrinsics_source": ["unknown"]}}


def test_fit_config_applies_the_recipe_budget_and_overrides():
    settings = FitSettings(inputs=(Path("v.mp4"),), out=Path("o"))
    config = fit_config(settings, _record("hand-held", learn=True))
    assert (config.data.height, config.data.width, config.model.width) == (88, 152, 0.25)
    assert config.model.learn_intrinsics and config.loss.normalize_smoothness
    assert config.train.time_budget_s == 600 and config.train.max_steps is None
    hand_held = config.with_overrides(list(HAND_HELD))
    assert config.to_dict() == hand_held.to_dict()
    vehicle = fit_config(FitSettings(inputs=(Path("v.mp4"),), out=Path("o"), steps=50,
                                     overrides=("train.lr=5e-4",)), _record("vehicle", learn=False))
    assert vehicle.to_dict() == vehicle.with_overrides(list(VEHICLE)).to_dict()
    assert vehicle.train.max_steps == 50 and vehicle.train.time_budget_s is None and vehicle.train.lr == 5e-4
    assert vehicle.model.learn_mount and vehicle.model.mount_axes == "vertical"


def test_a_fit_that_learns_the_camera_learns_no_mount():
    """The vehicle recipe's mount is off where the camera is learned (`vid2depth.config.vehicle_recipe`),
    and `--set` still wins over it."""
    settings = FitSettings(inputs=(Path("v.mp4"),), out=Path("o"))
    learned = fit_config(settings, _record("vehicle", learn=True))
    assert learned.model.learn_intrinsics and not learned.model.learn_mount
    assert learned.model.motion_model == "vehicle" and learned.model.constant_speed
    asked = fit_config(dataclasses.replace(settings, overrides=("model.learn_mount=true",)), _record("vehicle", learn=True))
    assert asked.model.learn_mount and asked.model.mount_axes == "vertical"


def test_learned_intrinsics_scale_to_the_full_frame():
    # Training frames 88x152 of 720x1280: sx = 1280/152, sy = 720/88; centres map by (u + 0.5) * s - 0.5.
    K = np.array([[100.0, 0, 75.5], [0, 98.0, 43.5], [0, 0, 1]])
    settings = FitSettings(inputs=(Path("v.mp4"),), out=Path("o"))
    got = _full_frame_intrinsics(settings, _record(), K)
    fx, fy, cx, cy = got["fx_fy_cx_cy"]
    assert fx == pytest.approx(100 * 1280 / 152) and fy == pytest.approx(98 * 720 / 88)
    assert cx == pytest.approx(639.5) and cy == pytest.approx(359.5)  # the centre stays the centre
    assert got["size"] == [720, 1280] and got["source"] == "learned in training"
    # A learned camera is never reported for crops, and a given one wins.
    assert _full_frame_intrinsics(settings, _record(crops="three"), K) is None
    given = FitSettings(inputs=(Path("v.mp4"),), out=Path("o"), hfov_deg=90.0)
    fx, _, cx, _ = _full_frame_intrinsics(given, _record(), K)["fx_fy_cx_cy"]
    assert fx == pytest.approx(640.0) and cx == pytest.approx(639.5)


def test_score_depth_against_truth(tmp_path):
    rng = np.random.default_rng(0)
    truth = [rng.uniform(2, 40, size=(12, 16)).astype(np.float32) for _ in range(3)]
    (tmp_path / "depth").mkdir()
    for i, t in enumerate(truth):
        np.save(tmp_path / "depth" / f"frame_{i:06d}.npy", 3 * t)  # exact after median scaling
    scores = score_depth(tmp_path / "depth", truth)
    assert scores["abs_rel"] < 1e-6 and scores["a1"] == 1.0 and scores["constant_abs_rel"] > 0.3
    assert scores["frames"] == 3
    # A smaller prediction is resized to the truth: a smooth field half the size scores nearly exact.
    rows, cols = np.meshgrid(np.arange(12.0), np.arange(16.0), indexing="ij")
    smooth = (5 + rows + 0.5 * cols).astype(np.float32)
    for i in range(3):
        np.save(tmp_path / "depth" / f"frame_{i:06d}.npy", smooth[::2, ::2])
    assert score_depth(tmp_path / "depth", [smooth] * 3)["abs_rel"] < 0.03
    with pytest.raises(ValueError, match="2 ground-truth frames"):
        score_depth(tmp_path / "depth", truth[:2])


def _video_folder(path: Path, frames: int = 4) -> Path:
    path.mkdir(parents=True)
    for i in range(frames):
        Image.fromarray(np.full((36, 64, 3), 40 * i, np.uint8)).save(path / f"{i:03d}.png")
    return path


@pytest.mark.parametrize("argv, message", [
    (["missing.mp4"], "missing.mp4: input does not exist"),
    (["FOLDER", "--budget", "0"], "--budget must be a positive number of seconds, got 0.0"),
    (["FOLDER", "--steps", "0"], "--steps must be >= 1, got 0"),
    (["FOLDER", "--height", "60", "--width", "96"], "--height must be a positive multiple of 8, got 60"),
    (["FOLDER", "--height", "64"], "give --height and --width together"),
    (["FOLDER", "--cloud-every", "0"], "--cloud-every must be >= 1, got 0"),
    (["FOLDER", "--hfov", "190"], "--hfov must be in (0, 180) degrees, got 190.0"),
    (["FOLDER", "--resume"], "nothing to resume"),
])
def test_bad_input_is_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    folder = _video_folder(tmp_path / "frames")
    argv = [str(folder) if a == "FOLDER" else a for a in argv]
    assert main(["fit", *argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_a_non_empty_out_is_refused(tmp_path, capsys):
    folder = _video_folder(tmp_path / "frames")
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert main(["fit", str(folder), "--out", str(out)]) == 2
    assert "the folder is not empty; pass --resume" in capsys.readouterr().err
    assert (out / "mine.txt").read_text() == "keep"
    assert not (out / "fit.json").exists()


def test_overwrite_never_deletes_an_input(tmp_path, capsys):
    out = tmp_path / "out"
    folder = _video_folder(out.parent / "out_frames")
    inside = _video_folder(out / "data")  # the user's frames where the fit keeps its data
    assert main(["fit", str(inside), "--out", str(out), "--overwrite"]) == 2
    assert "--overwrite would delete an input" in capsys.readouterr().err
    assert len(list(inside.iterdir())) == 4 and folder.is_dir()


def test_resume_takes_the_seed_lr_overrides_and_given_camera_from_the_record():
    record = {"choices": {"seed": 3, "lr": 5e-4, "overrides": ["loss.ssim_weight=0.5"],
                          "given_intrinsics": [100.0, 100.0, 64.0, 36.0], "given_hfov_deg": None}}
    settings = resumed_settings(FitSettings(inputs=(Path("v.mp4"),), out=Path("o"), hfov_deg=70.0), record)
    assert (settings.seed, settings.lr, settings.overrides) == (3, 5e-4, ("loss.ssim_weight=0.5",))
    assert settings.intrinsics == (100.0, 100.0, 64.0, 36.0) and settings.hfov_deg is None
    record["choices"].update(given_intrinsics=None, given_hfov_deg=50.9)
    settings = resumed_settings(FitSettings(inputs=(Path("v.mp4"),), out=Path("o")), record)
    assert settings.intrinsics is None and settings.hfov_deg == 50.9
    # A fit.json written before the camera was stored keeps this invocation's camera flags.
    old = {"choices": {"seed": 0, "lr": 1e-3, "overrides": []}}
    assert resumed_settings(FitSettings(inputs=(Path("v.mp4"),), out=Path("o"), hfov_deg=64.0), old).hfov_deg == 64.0
