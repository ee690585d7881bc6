import json

import numpy as np
import pytest
from kitti_fixtures import make_kitti_raw
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import DataConfig
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import ExampleRef, read_intrinsics, read_split
from vid2depth.data.kitti_calib import CalibrationError
from vid2depth.data.kitti_raw import eigen_test_files, eigen_test_scenes, prepare_kitti_raw, static_frames
from vid2depth.data.prepare import PrepareSettings
from vid2depth.eval.kitti_depth import generate_depth_map

SETTINGS = PrepareSettings(height=16, width=40, workers=1)
# 0002 is an Eigen test scene; 0011's frames 117..231 are in the published static list.
DRIVES = {"0001": range(6), "0002": range(5), "0011": range(112, 122)}


@pytest.fixture
def raw(tmp_path):
    return make_kitti_raw(tmp_path / "raw", drives=DRIVES, height=24, width=80)


def _refs(out):
    return sorted(read_split(out, "train") + read_split(out, "val"), key=lambda r: (r.folder, r.frame_id))


def test_counts_test_scenes_and_static_frames(raw, tmp_path):
    out = tmp_path / "out"
    result = prepare_kitti_raw(raw.root, out, SETTINGS)
    refs = _refs(out)
    folders = {r.folder for r in refs}
    assert folders == {f"2011_09_26_drive_{d}_sync_{c:02d}" for d in ("0001", "0011") for c in (2, 3)}
    # 0001: 6 frames -> 4 examples a camera; 0011: frames 112..116 kept -> 3 a camera.
    assert len(refs) == 2 * 4 + 2 * 3 == result.train + result.val
    assert result.val == 1
    assert {r.frame_id for r in refs if "0011" in r.folder} == {"0000000113", "0000000114", "0000000115"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["excluded_test_scenes"] == ["2011_09_26_drive_0002"]
    assert manifest["counts"]["static_frames_removed_by_list"] == 2 * 5
    assert manifest["counts"]["excluded_test_scene_drives"] == 1
    assert not (out / "2011_09_26_drive_0002_sync_02").exists()


def test_static_neighbours_are_the_adjacent_kept_frames(raw, tmp_path):
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, SETTINGS, static={"2011_09_26 2011_09_26_drive_0001_sync 0000000002"},
                      exclude_scenes=())
    ids = [r.frame_id for r in _refs(out) if r.folder == "2011_09_26_drive_0001_sync_02"]
    # Kept 0, 1, 3, 4, 5: examples (0,1,3), (1,3,4), (3,4,5).
    assert ids == ["0000000001", "0000000003", "0000000004"]
    assert any("0002" in r.folder for r in _refs(out))


def test_intrinsics_hand_computed(raw, tmp_path):
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, SETTINGS)
    sx, sy = 40 / 80, 16 / 24
    for camera in (2, 3):
        P = raw.projections[camera]
        expected = [[P[0, 0] * sx, 0, (P[0, 2] + 0.5) * sx - 0.5], [0, P[1, 1] * sy, (P[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]]
        ref = ExampleRef(f"2011_09_26_drive_0001_sync_{camera:02d}", "0000000002")
        np.testing.assert_allclose(read_intrinsics(ref.cam_path(out)), expected, rtol=1e-12)


def test_example_is_three_resized_frames_side_by_side(raw, tmp_path):
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, SETTINGS)
    ref = ExampleRef("2011_09_26_drive_0001_sync_02", "0000000002")
    strip = np.asarray(Image.open(ref.image_path(out))).astype(float)
    assert strip.shape == (16, 120, 3)
    sources = [np.asarray(Image.open(raw.image_path("0001", 2, f)).resize((40, 16), Image.Resampling.BILINEAR))
               for f in range(6)]
    for k in range(3):
        errors = [np.abs(strip[:, 40 * k : 40 * (k + 1)] - s).mean() for s in sources]
        # JPEG blurs this noisy texture, but each slot is far closer to its own frame (1, 2, 3).
        assert int(np.argmin(errors)) == k + 1 and errors[k + 1] < 20


def test_missing_calibration_names_the_file(tmp_path):
    root = make_kitti_raw(tmp_path / "raw", drives={"0001": range(4)}, calib=False).root
    with pytest.raises(CalibrationError, match=r"2011_09_26/calib_cam_to_cam.txt: calibration file is missing"):
        prepare_kitti_raw(root, tmp_path / "out", SETTINGS)


def test_truncated_png_is_skipped_and_recorded(raw, tmp_path):
    bad = raw.image_path("0001", 2, 3)
    bad.write_bytes(bad.read_bytes()[:100])
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, SETTINGS)
    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["input"] for s in manifest["skipped"]] == [str(bad)]
    assert "cannot read image" in manifest["skipped"][0]["reason"]
    ids = [r.frame_id for r in _refs(out) if r.folder == "2011_09_26_drive_0001_sync_02"]
    assert ids == ["0000000001"]  # frames 0-2 only; 4-5 are too few


def test_rerun_is_idempotent_and_parallel_matches_serial(raw, tmp_path):
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    prepare_kitti_raw(raw.root, serial, SETTINGS)
    result = prepare_kitti_raw(raw.root, parallel, PrepareSettings(height=16, width=40, workers=2))
    assert result.written == 14
    for name in ("train.txt", "val.txt"):
        assert (serial / name).read_text() == (parallel / name).read_text()
    stamps = {p: p.stat().st_mtime_ns for p in parallel.rglob("*.jpg")}
    again = prepare_kitti_raw(raw.root, parallel, SETTINGS)
    assert (again.written, again.existing) == (0, 14)
    assert {p: p.stat().st_mtime_ns for p in parallel.rglob("*.jpg")} == stamps
    assert json.loads((parallel / "manifest.json").read_text())["counts"]["examples"] == 14


def test_cli_prepares_data_the_trainer_reads(raw, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["prepare", "kitti-raw", "--input", str(raw.root), "--out", str(out),
                 "--height", "16", "--width", "40", "--workers", "1"])
    assert code == 0
    assert "14 examples (13 train, 1 val; 14 written" in capsys.readouterr().out
    dataset = ExampleDataset(DataConfig(roots=(str(out),), height=16, width=40), "train")
    sample = dataset[0]
    assert tuple(sample["images"].shape) == (3, 3, 16, 40)


def test_cli_reports_missing_calibration_in_one_line(tmp_path, capsys):
    root = make_kitti_raw(tmp_path / "raw", drives={"0001": range(4)}, calib=False).root
    assert main(["prepare", "kitti-raw", "--input", str(root), "--out", str(tmp_path / "o"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "calib_cam_to_cam.txt: calibration file is missing" in err[0]


def test_shipped_lists():
    scenes = eigen_test_scenes()
    assert len(scenes) == 28 and "2011_09_26_drive_0002" in scenes
    files = eigen_test_files()
    assert len(files) == 697 and files[0] == "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png"
    assert {f.split("/")[1][: -len("_sync")] for f in files} == scenes
    static = static_frames()
    assert len(static) == 8044 and "2011_09_26 2011_09_26_drive_0011_sync 0000000117" in static


def test_date_folder_as_input_and_every(raw, tmp_path):
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root / "2011_09_26", out, SETTINGS, every=2, cameras=(2,))
    ids = {r.folder: [] for r in _refs(out)}
    for r in _refs(out):
        ids[r.folder].append(r.frame_id)
    # 0001: frames 0, 2, 4 -> one example; 0011: kept 112..116 -> 112, 114, 116 -> one.
    assert ids == {"2011_09_26_drive_0001_sync_02": ["0000000002"], "2011_09_26_drive_0011_sync_02": ["0000000114"]}


def test_no_date_folders_is_an_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no KITTI raw date folders"):
        prepare_kitti_raw(tmp_path / "empty", tmp_path / "out", SETTINGS)
    with pytest.raises(FileNotFoundError, match="KITTI raw folder does not exist"):
        prepare_kitti_raw(tmp_path / "missing", tmp_path / "out", SETTINGS)


def test_val_examples_get_sparse_velodyne_depth(tmp_path):
    raw = make_kitti_raw(tmp_path / "raw", drives={"0001": range(8), "0005": range(6)}, height=24, width=80,
                         velodyne=True)  # fmt: skip
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, PrepareSettings(height=16, width=40, workers=1, val_fraction=0.25))
    val, train = read_split(out, "val"), read_split(out, "train")
    assert len(val) >= 2 and train
    assert not any(ref.depth_path(out).exists() for ref in train)
    for ref in val:
        strip = np.load(ref.depth_path(out))
        assert strip.shape == (16, 3 * 40)
        valid = strip[strip > 0]
        # The fixture's points lie 5-40 m ahead; many fall outside the image or share a pixel.
        assert 0 < valid.size < strip.size and valid.min() >= 5 and valid.max() <= 40
    # The centre frame of the first val example is the one the Eigen projection gives, resized.
    ref = val[0]
    drive, camera = ref.folder[: -len("_02")], int(ref.folder[-2:])
    full = generate_depth_map(raw.root / raw.date, raw.drive_dir(drive[len("2011_09_26_drive_"):-len("_sync")])
                              / "velodyne_points" / "data" / f"{ref.frame_id}.bin", camera)  # fmt: skip
    v, u = np.nonzero(full)
    expected = np.full(16 * 40, np.inf)
    np.minimum.at(expected, ((v + 0.5) * 16 / 24).astype(int) * 40 + ((u + 0.5) * 40 / 80).astype(int), full[v, u])
    expected[np.isinf(expected)] = 0
    np.testing.assert_allclose(np.load(ref.depth_path(out))[:, 40:80], expected.reshape(16, 40), rtol=1e-6)
    dataset = ExampleDataset(DataConfig(roots=(str(out),), height=16, width=40), "val")
    assert dataset.has_depth and dataset[0]["depth"].shape == (3, 1, 16, 40)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["val_depth"]["examples"] == len(val)


def test_no_val_depth_without_scans(tmp_path):
    raw = make_kitti_raw(tmp_path / "raw", drives={"0001": range(6)}, height=24, width=80, velodyne=True)
    scans = sorted((raw.drive_dir("0001") / "velodyne_points" / "data").glob("*.bin"))
    scans[len(scans) // 2].unlink()
    out = tmp_path / "out"
    prepare_kitti_raw(raw.root, out, PrepareSettings(height=16, width=40, workers=1, val_fraction=0.5))
    assert not list(out.rglob("*_depth.npy"))
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["val_depth"]["examples"] == 0 and "velodyne file(s) missing" in manifest["val_depth"]["reason"]
