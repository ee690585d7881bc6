"""The dataset writer: layout, ground truth, the training reader, resume, video, errors."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import av
import numpy as np
import pytest
import torch

from vid2depth.config import DataConfig
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import ExampleRef, FormatError, read_example_image, read_intrinsics, read_split
from PIL import Image

from vid2depth.data.synthetic import dataset as synth_dataset
from vid2depth.data.synthetic.dataset import (
    KIND_LEVELS,
    SynthSettings,
    generate_dataset,
    load_sequence,
    read_poses,
    render_sequence,
    write_poses,
    write_video,
)
from vid2depth.geometry.camera import intrinsics_from_hfov

TINY = SynthSettings(kind="street", motion="drive", height=24, width=64)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    manifest = generate_dataset(out, TINY, num_scenes=2, frames_per_scene=5, seed=1, num_val_scenes=1,
                                num_test_scenes=1, write_videos=True, progress=False)
    return out, manifest


class TestLayout:
    def test_splits_and_counts(self, tiny_dataset):
        out, manifest = tiny_dataset
        assert manifest["complete"] and manifest["counts"] == {"train": 6, "val": 3, "test": 3}
        assert [r.name() for r in read_split(out, "train")][:3] == ["train_000/000001", "train_000/000002",
                                                                      "train_000/000003"]
        assert {r.folder for r in read_split(out, "test")} == {"test_000"}
        assert json.loads((out / "manifest.json").read_text())["counts"] == manifest["counts"]

    def test_examples_are_three_consecutive_frames_with_depth(self, tiny_dataset):
        out, _ = tiny_dataset
        sequence = load_sequence(out / "sequences" / "train_001")
        ref = ExampleRef("train_001", "000002")
        frames = read_example_image(out, ref, 3)
        for k, frame in enumerate(frames):  # JPEG, so close to the lossless sequence frames
            assert np.abs(frame.astype(float) - sequence.frames[1 + k]).mean() < 6.0
        depth = np.load(ref.depth_path(out))
        np.testing.assert_array_equal(depth, np.concatenate(list(sequence.depths[1:4]), axis=1))
        np.testing.assert_allclose(read_intrinsics(ref.cam_path(out)), sequence.K)

    def test_sequence_ground_truth(self, tiny_dataset):
        out, _ = tiny_dataset
        sequence = load_sequence(out / "sequences" / "test_000")
        assert sequence.frames.shape == (5, 24, 64, 3) and sequence.depths.shape == (5, 24, 64)
        np.testing.assert_array_equal(sequence.poses[0], np.eye(4))  # world = first camera
        assert np.all(sequence.poses[1:, 2, 3] > 0)  # driving forward along +z
        valid = sequence.depths[sequence.depths > 0]
        assert (sequence.depths == 0).any() and valid.min() > 1.0  # sky is invalid, road is not
        np.testing.assert_allclose(sequence.K, intrinsics_from_hfov(64, 24, 81.0).double().numpy(), rtol=1e-6)  # float32 there
        assert sequence.fps == 10.0

    def test_training_reader_reads_it(self, tiny_dataset):
        out, _ = tiny_dataset
        data = ExampleDataset(DataConfig(roots=(str(out),), height=24, width=64), "train")
        sample = data[0]
        assert sample["images"].shape == (3, 3, 24, 64) and sample["depth"].shape == (3, 1, 24, 64)
        assert torch.all(sample["depth"] >= 0)

    def test_video_decodes_to_the_frames(self, tiny_dataset):
        out, _ = tiny_dataset
        sequence = load_sequence(out / "sequences" / "val_000")
        with av.open(str(out / "sequences" / "val_000" / "video.mp4")) as container:
            decoded = np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])
        assert decoded.shape == sequence.frames.shape
        assert np.abs(decoded.astype(float) - sequence.frames).mean() < 12.0


class TestDeterminism:
    def test_same_seed_same_sequence(self):
        a = render_sequence(TINY, 3, seed=4)
        b = render_sequence(TINY, 3, seed=4)
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.depths, b.depths)
        np.testing.assert_array_equal(a.poses, b.poses)
        c = render_sequence(TINY, 3, seed=5)
        assert not np.array_equal(a.frames, c.frames)

    def test_a_scene_does_not_depend_on_the_number_of_scenes(self, tmp_path, tiny_dataset):
        out, _ = tiny_dataset
        generate_dataset(tmp_path / "one", TINY, num_scenes=1, frames_per_scene=5, seed=1, num_test_scenes=0,
                         progress=False)
        a = load_sequence(tmp_path / "one" / "sequences" / "train_000")
        b = load_sequence(out / "sequences" / "train_000")
        np.testing.assert_array_equal(a.frames, b.frames)
        assert not (tmp_path / "one" / "test.txt").exists()

    def test_parallel_workers_write_the_same_dataset(self, tmp_path):
        kwargs = dict(num_scenes=2, frames_per_scene=3, seed=2, num_test_scenes=0, progress=False)
        generate_dataset(tmp_path / "serial", TINY, workers=1, **kwargs)
        generate_dataset(tmp_path / "parallel", TINY, workers=2, **kwargs)
        for name in ("train_000", "train_001", "val_000"):
            a = load_sequence(tmp_path / "serial" / "sequences" / name)
            b = load_sequence(tmp_path / "parallel" / "sequences" / name)
            np.testing.assert_array_equal(a.frames, b.frames)
            np.testing.assert_array_equal(a.depths, b.depths)
        assert read_split(tmp_path / "serial", "train") == read_split(tmp_path / "parallel", "train")

    def test_every_keeps_every_nth_frame_of_the_motion(self):
        settings = SynthSettings(kind="park", motion="bike", height=12, width=32)
        strided = render_sequence(dataclasses.replace(settings, every=3), 8, seed=3)
        single = render_sequence(settings, 8, seed=3)
        assert strided.fps == 10.0 and single.fps == 30.0
        step = lambda poses: np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).mean()
        assert step(strided.poses) == pytest.approx(3 * step(single.poses), rel=0.25)
        assert step(single.poses) == pytest.approx(0.3, rel=0.25)

    def test_every_is_in_the_manifest_only_when_it_strides(self, tmp_path, tiny_dataset):
        assert "every" not in tiny_dataset[1]["synthetic"]
        manifest = generate_dataset(tmp_path / "strided", dataclasses.replace(TINY, every=2), num_scenes=1,
                                    frames_per_scene=3, num_test_scenes=0, progress=False)
        assert manifest["synthetic"]["every"] == 2

    @pytest.mark.parametrize("overrides, height, pitch", [
        ({}, 1.65, 0.0), ({"camera_height": 1.3}, 1.3, 0.0), ({"camera_pitch_deg": -3.0}, 1.65, -3.0),
        ({"camera_height": 1.3, "camera_pitch_deg": -3.0}, 1.3, -3.0),
    ])
    def test_camera_height_and_pitch_are_the_ground_planes(self, overrides, height, pitch):
        """The road below the image centre, back-projected with its depth, is a plane `height`
        below the camera, tilted by the pitch (the drive's own shake is 0.2 degrees, its bob 1 cm)."""
        settings = SynthSettings(kind="street", motion="drive", height=48, width=128, **overrides)
        depth = render_sequence(settings, 1, seed=1).depths[0]
        v, u = np.mgrid[38:48, 45:83]
        z = depth[v, u]
        assert (z > 0).all()
        points = ((np.linalg.inv(settings.intrinsics()) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])) * z.ravel()).T
        centre = points.mean(axis=0)
        normal = np.linalg.svd(points - centre)[2][2]
        normal = normal if normal[1] > 0 else -normal  # pointing down, the camera's +y
        assert abs(centre @ normal) == pytest.approx(height, abs=0.03)
        # Looking down tilts the ground's normal, seen from the camera, towards its +z.
        assert -np.degrees(np.arcsin(normal[2])) == pytest.approx(pitch, abs=0.5)

    def test_camera_is_in_the_manifest_only_when_set(self, tmp_path, tiny_dataset):
        assert not {"camera_height", "camera_pitch_deg"} & tiny_dataset[1]["synthetic"].keys()
        manifest = generate_dataset(tmp_path / "camera", dataclasses.replace(TINY, camera_height=1.3), num_scenes=1,
                                    frames_per_scene=3, num_test_scenes=0, progress=False)
        assert manifest["synthetic"]["camera_height"] == 1.3 and "camera_pitch_deg" not in manifest["synthetic"]

    def test_exposure_jitter_changes_brightness_not_geometry(self):
        plain = render_sequence(TINY, 4, seed=2)
        jittered = render_sequence(SynthSettings(kind="street", height=24, width=64, exposure_jitter=0.2), 4, seed=2)
        np.testing.assert_array_equal(plain.depths, jittered.depths)
        ratio = jittered.frames.reshape(4, -1).mean(1) / plain.frames.reshape(4, -1).mean(1)
        assert np.ptp(ratio) > 0.02


def _dataset_digest(out) -> str:
    """SHA-256 over every file's relative path and content (PNGs by their pixels, so the digest
    does not depend on the zlib that compressed them)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(out)).encode())
        if path.suffix == ".png":
            with Image.open(path) as image:
                digest.update(np.asarray(image).tobytes())
        else:
            digest.update(path.read_bytes())
    return digest.hexdigest()


class TestMovingObjects:
    def test_static_world_is_unchanged(self, tmp_path):
        # The digest of this dataset as written before moving objects existed (main at 463eaf4):
        # with the default of 0 moving objects, every file (manifest included) is the same.
        generate_dataset(tmp_path, SynthSettings(height=16, width=48), num_scenes=1, frames_per_scene=3, seed=7,
                         num_test_scenes=0, progress=False, image_format="png")
        assert _dataset_digest(tmp_path) == "58ce546d2d316ab725a988df3ac35f61e990eacacffb5ffcb75b6cb05a2be715"
        assert not (tmp_path / "sequences" / "train_000" / "moving").exists()

    def test_masks_are_written_and_read_back(self, tmp_path):
        settings = SynthSettings(height=24, width=64, moving_objects=3)
        manifest = generate_dataset(tmp_path, settings, num_scenes=1, frames_per_scene=3, seed=2, num_test_scenes=0,
                                    progress=False)
        assert manifest["synthetic"]["moving_objects"] == 3
        rendered = render_sequence(settings, 3, np.random.SeedSequence(2, spawn_key=(0, 0)))
        loaded = load_sequence(tmp_path / "sequences" / "train_000")
        assert rendered.moving.any() and rendered.moving.dtype == bool
        np.testing.assert_array_equal(loaded.moving, rendered.moving)
        np.testing.assert_array_equal(loaded.depths, rendered.depths)
        # The vehicles' kinds too, as the masks' grey levels.
        np.testing.assert_array_equal(loaded.vehicle_kind, rendered.vehicle_kind)
        np.testing.assert_array_equal(rendered.vehicle_kind != -1, rendered.moving)
        levels = np.asarray(Image.open(tmp_path / "sequences" / "train_000" / "moving" / "000000.png"))
        assert set(np.unique(levels)) <= {0, *KIND_LEVELS} and len(np.unique(levels)) > 1

    def test_masks_of_older_datasets_read_as_moving_of_unknown_kind(self, tmp_path):
        # Older versions wrote 255 on every vehicle: the mask reads back, the kinds are unknown.
        settings = SynthSettings(height=24, width=64, moving_objects=3)
        generate_dataset(tmp_path, settings, num_scenes=1, frames_per_scene=3, seed=2, num_test_scenes=0,
                         progress=False)
        directory = tmp_path / "sequences" / "train_000"
        new = load_sequence(directory)
        for path in sorted((directory / "moving").glob("*.png")):
            Image.fromarray((np.asarray(Image.open(path)) > 0).astype(np.uint8) * 255).save(path)
        old = load_sequence(directory)
        np.testing.assert_array_equal(old.moving, new.moving)
        assert new.vehicle_kind is not None and old.vehicle_kind is None

    def test_moving_objects_keep_the_static_scene(self):
        # The traffic draws from its own random stream: the camera path and, away from the
        # vehicles, what the camera sees stay those of the static world with the same seed.
        static = render_sequence(TINY, 3, seed=4)
        moving = render_sequence(SynthSettings(kind="street", height=24, width=64, moving_objects=3), 3, seed=4)
        np.testing.assert_array_equal(moving.poses, static.poses)
        assert moving.moving.any() and (moving.depths[~moving.moving] == static.depths[~moving.moving]).mean() > 0.8


class TestResume:
    def test_rerun_with_same_settings_skips_complete_scenes(self, tmp_path, monkeypatch):
        out = tmp_path / "d"
        first = generate_dataset(out, TINY, num_scenes=1, frames_per_scene=3, seed=0, num_test_scenes=0, progress=False)

        def no_render(*args, **kwargs):
            raise AssertionError("a complete scene was rendered again")

        monkeypatch.setattr(synth_dataset, "render_sequence", no_render)
        assert generate_dataset(out, TINY, num_scenes=1, frames_per_scene=3, seed=0, num_test_scenes=0,
                                progress=False) == first

    def test_incomplete_scene_is_rendered_again(self, tmp_path):
        out = tmp_path / "d"
        generate_dataset(out, TINY, num_scenes=1, frames_per_scene=3, seed=0, num_test_scenes=0, progress=False)
        (out / "sequences" / "val_000" / "poses.txt").unlink()
        generate_dataset(out, TINY, num_scenes=1, frames_per_scene=3, seed=0, num_test_scenes=0, progress=False)
        assert len(read_poses(out / "sequences" / "val_000" / "poses.txt")) == 3

    def test_refuses_a_foreign_or_different_folder(self, tmp_path):
        (tmp_path / "foreign").mkdir()
        (tmp_path / "foreign" / "notes.txt").write_text("mine")
        with pytest.raises(ValueError, match="not empty"):
            generate_dataset(tmp_path / "foreign", TINY, num_scenes=1, frames_per_scene=3, progress=False)
        generate_dataset(tmp_path / "d", TINY, num_scenes=1, frames_per_scene=3, num_test_scenes=0, progress=False)
        with pytest.raises(ValueError, match="not empty"):
            generate_dataset(tmp_path / "d", TINY, num_scenes=1, frames_per_scene=3, seed=9, progress=False)
        generate_dataset(tmp_path / "foreign", TINY, num_scenes=1, frames_per_scene=3, num_test_scenes=0,
                         overwrite=True, progress=False)
        assert (tmp_path / "foreign" / "notes.txt").read_text() == "mine"  # overwrite deletes nothing


class TestPosesFile:
    def test_round_trip_and_kitti_layout(self, tmp_path):
        poses = np.tile(np.eye(4), (3, 1, 1))
        poses[:, :3, 3] = np.arange(9).reshape(3, 3) * 0.5
        poses[1, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
        write_poses(tmp_path / "p.txt", poses)
        lines = (tmp_path / "p.txt").read_text().splitlines()
        assert len(lines) == 3 and all(len(line.split()) == 12 for line in lines)
        assert float(lines[2].split()[3]) == 3.0  # row-major 3x4: the 4th number is tx
        np.testing.assert_array_equal(read_poses(tmp_path / "p.txt"), poses)

    def test_malformed(self, tmp_path):
        (tmp_path / "p.txt").write_text("1 2 3\n")
        with pytest.raises(FormatError, match="p.txt:1"):
            read_poses(tmp_path / "p.txt")
        with pytest.raises(FormatError, match="missing"):
            read_poses(tmp_path / "none.txt")


class TestBadArguments:
    @pytest.mark.parametrize("kwargs,match", [
        ({"frames_per_scene": 0}, "frames per scene"),
        ({"frames_per_scene": 2}, "frames per scene"),
        ({"num_scenes": 0}, "training scene"),
        ({"num_val_scenes": 0}, "validation"),
        ({"seed": -1}, "seed"),
        ({"workers": 0}, "workers"),
    ])
    def test_generate(self, tmp_path, kwargs, match):
        args = {"num_scenes": 1, "frames_per_scene": 3, **kwargs}
        with pytest.raises(ValueError, match=match):
            generate_dataset(tmp_path / "x", TINY, progress=False, **args)

    @pytest.mark.parametrize("kwargs,match", [
        ({"hfov_deg": 0.0}, "field of view"),
        ({"hfov_deg": -10.0}, "field of view"),
        ({"hfov_deg": 180.0}, "field of view"),
        ({"height": 0}, "size"),
        ({"kind": "moon"}, "kind"),
        ({"motion": "fly"}, "motion"),
        ({"exposure_jitter": -1.0}, "exposure"),
        ({"moving_objects": -1}, "moving objects"),
        ({"kind": "park", "moving_objects": 1}, "street"),
        ({"every": 0}, "frame stride"),
        ({"camera_height": 0.0}, "camera height"),
        ({"camera_pitch_deg": 60.0}, "camera pitch"),
    ])
    def test_settings(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            SynthSettings(**kwargs)

    def test_zero_frames(self):
        with pytest.raises(ValueError, match="at least 1 frame"):
            render_sequence(TINY, 0, seed=0)

    def test_video_needs_even_size(self, tmp_path):
        with pytest.raises(ValueError, match="even"):
            write_video(np.zeros((2, 5, 8, 3), np.uint8), tmp_path / "v.mp4", 10.0)
        with pytest.raises(ValueError, match="even"):
            generate_dataset(tmp_path / "x", SynthSettings(height=25, width=64), num_scenes=1, frames_per_scene=3,
                             write_videos=True, progress=False)

    def test_load_sequence_names_the_problem(self, tmp_path, tiny_dataset):
        out, _ = tiny_dataset
        with pytest.raises(FileNotFoundError, match="missing"):
            load_sequence(tmp_path / "nothing")
        broken = tmp_path / "broken"
        broken.mkdir()
        (broken / "poses.txt").write_text((out / "sequences" / "train_000" / "poses.txt").read_text())
        (broken / "cam.txt").write_text((out / "sequences" / "train_000" / "cam.txt").read_text())
        with pytest.raises(FormatError, match="0 images"):
            load_sequence(broken)

    def test_missing_masks_are_named(self, tmp_path):
        generate_dataset(tmp_path / "d", SynthSettings(height=16, width=48, moving_objects=1), num_scenes=1,
                         frames_per_scene=3, num_test_scenes=0, progress=False)
        sequence = tmp_path / "d" / "sequences" / "train_000"
        (sequence / "moving" / "000001.png").unlink()
        with pytest.raises(FormatError, match="2 moving-object masks for 3 poses"):
            load_sequence(sequence)
