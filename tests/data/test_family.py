"""The family of evaluation worlds: drawn settings and their ranges, the streets, the car, the
imaging chain, a tiny rendered world (layout, exact depth and poses), the CLI, and the demo's world
left as it was."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import DataConfig
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import read_split
from vid2depth.data.prepare import scale_intrinsics_np
from vid2depth.data.synthetic import load_sequence
from vid2depth.data.synthetic.driving import MAX_SPEED, drive
from vid2depth.data.synthetic.family import (
    FAMILY_FPS,
    GROUPS,
    Choice,
    FamilySettings,
    Span,
    WorldSettings,
    family_settings,
    generate_family_dataset,
    parameter_table,
    read_world,
    render_family_sequence,
)
from vid2depth.data.synthetic.imaging import (
    image_motion,
    jpeg_round_trip,
    motion_blur,
    reduce,
    sensor,
    supersampled_intrinsics,
)
from vid2depth.data.synthetic.roads import random_network
from vid2depth.data.synthetic.streets import make_family_street
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.geometry.warp import inverse_warp

SEEDS = range(50)


def _ranges():
    """(group, field, range) of every drawn parameter."""
    return [(name, f.name, f.metadata["range"]) for name, cls in GROUPS.items() for f in dataclasses.fields(cls)]


def _steady(world: WorldSettings, **imaging) -> WorldSettings:
    """`world` with a car that keeps moving (10 m/s, no stops) and the finest render kept cheap."""
    driving = dataclasses.replace(world.driving, cruise_speed=10.0, stops_per_km=0.0, junction_stop_probability=0.0)
    return dataclasses.replace(world, driving=driving,
                               imaging=dataclasses.replace(world.imaging, render_factor=2, **imaging))


class TestSettings:
    def test_same_seed_same_world_and_different_seeds_different_worlds(self):
        assert family_settings(3) == family_settings(3)
        worlds = [family_settings(seed) for seed in range(10)]
        assert len({json.dumps(w.to_dict(), sort_keys=True) for w in worlds}) == 10
        # Every parameter differs between two worlds (none is drawn from a stream shared by seeds).
        first, second = worlds[0].to_dict(), worlds[1].to_dict()
        varying = [(g, k) for g in GROUPS for k in first[g] if first[g][k] != second[g][k]]
        assert len(varying) > 0.8 * len(_ranges())

    def test_every_drawn_parameter_lies_within_its_documented_range(self):
        values = {(group, name): [] for group, name, _ in _ranges()}
        for seed in SEEDS:
            record = family_settings(seed).to_dict()
            for group, name, _ in _ranges():
                values[(group, name)].append(record[group][name])
        for group, name, allowed in _ranges():
            drawn = values[(group, name)]
            if isinstance(allowed, Span):
                assert min(drawn) >= allowed.low and max(drawn) <= allowed.high, (group, name)
                # Wide ranges are used: 50 uniform draws cover most of the interval.
                assert max(drawn) - min(drawn) > 0.6 * (allowed.high - allowed.low), (group, name)
            else:
                assert set(drawn) <= set(allowed.options) and len(set(drawn)) == len(allowed.options), (group, name)

    def test_the_ranges_the_issue_asks_for(self):
        ranges = {f"{group}.{name}": r for group, name, r in _ranges()}
        assert (ranges["camera.hfov_deg"].low, ranges["camera.hfov_deg"].high) == (40.0, 90.0)
        assert (ranges["camera.height"].low, ranges["camera.height"].high) == (1.2, 2.2)
        assert (ranges["camera.pitch_deg"].low, ranges["camera.pitch_deg"].high) == (-6.0, 4.0)
        assert ranges["driving.cruise_speed"].high == MAX_SPEED == 14.0
        assert ranges["street.min_bend_radius"].low == 30.0
        assert ranges["imaging.render_factor"] == Choice((2, 3, 4))

    def test_record_round_trip_and_validation(self, tmp_path):
        world = family_settings(5)
        assert WorldSettings.from_dict(json.loads(json.dumps(world.to_dict()))) == world
        record = world.to_dict()
        record["camera"]["hfov_deg"] = 120.0
        with pytest.raises(ValueError, match="hfov_deg"):
            WorldSettings.from_dict(record)
        with pytest.raises(ValueError, match="family"):
            family_settings(1, family="tuned")
        with pytest.raises(ValueError, match="seed"):
            family_settings(-1)

    def test_parameter_table_documents_every_field(self):
        rows = parameter_table()
        assert len(rows) == len(_ranges()) and all(doc for _, _, doc in rows)
        page = (Path(__file__).parents[2] / "docs" / "worlds.md").read_text()
        missing = [name for name, allowed, _ in rows if f"| `{name}` | {allowed} |" not in page]
        assert not missing, f"docs/worlds.md lacks {missing} (print family.parameter_table())"


class TestStreetsAndDriving:
    def test_junction_turns_by_ninety_degrees_with_side_streets(self):
        # Beyond the family's ranges (every event a junction, every junction a turn): a plain namespace.
        street = types.SimpleNamespace(**{**dataclasses.asdict(family_settings(0).street), "junction_probability": 1.0,
                                          "turn_probability": 1.0, "block_length": 40.0})
        network = random_network(np.random.default_rng(1), 200.0, street)
        assert network.junctions and len(network.side_streets) == 2 * len(network.junctions)
        turns = np.diff(network.path.heading_table[[0, -1]])
        assert abs(abs(turns[0]) - np.pi / 2 * abs(sum(j.turn for j in network.junctions))) < 1e-6
        # The nearest road of a point on a side street is that side street.
        side = network.side_streets[0]
        lateral, _ = network.lateral_and_arclength(side.x_table[40:41] + 0.5 * np.cos(side.heading_table[40]),
                                                   side.z_table[40:41] - 0.5 * np.sin(side.heading_table[40]))
        assert abs(lateral[0] - 0.5) < 1e-6

    def test_objects_keep_off_the_roads(self):
        world = family_settings(2)
        scene = make_family_street(np.random.default_rng(0), world.street, world.light, 150.0)
        distance = np.abs(scene.route.lateral_and_arclength(scene.objects.center[:, 0], scene.objects.center[:, 2])[0])
        assert len(scene.objects) > 100 and distance.min() > scene.layout.lane_edge - 0.1

    @pytest.mark.parametrize("seed", [0, 1, 2, 3])
    def test_the_car_drives_within_its_limits(self, seed):
        world = family_settings(seed)
        driving = dataclasses.replace(world.driving, stops_per_km=4.0, junction_stop_probability=1.0)
        rng = np.random.default_rng(seed)
        frames = 200
        scene = make_family_street(rng, world.street, world.light, MAX_SPEED * frames / FAMILY_FPS + 40)
        car = drive(scene.route.path, scene.route.junctions, driving, world.camera, world.street.lanes_per_direction,
                    world.street.lane_width, FAMILY_FPS, frames, rng)
        R = car.T_world_cam[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        assert (car.speed >= 0).all() and car.speed.max() <= MAX_SPEED + 1e-9
        accel = np.diff(car.speed) * FAMILY_FPS
        assert accel.max() <= driving.acceleration + 0.05 and accel.min() >= -driving.deceleration - 0.05
        step = np.linalg.norm(np.diff(car.T_world_cam[:, :3, 3], axis=0), axis=1)
        assert step.max() < MAX_SPEED / FAMILY_FPS + 0.1
        height = -car.T_world_cam[:, 1, 3]
        assert np.abs(height - world.camera.height).max() < 0.15


class TestImaging:
    def test_reduction_is_prepares_area_average(self):
        image = np.random.default_rng(0).integers(0, 256, (12, 18, 3), dtype=np.uint8)
        reduced = reduce(image, 4, 6)
        blocks = image.reshape(4, 3, 6, 3, 3).astype(float).mean(axis=(1, 3))
        assert np.abs(reduced - blocks).max() <= 1.0

    def test_supersampled_intrinsics_reduce_back(self):
        K = np.array([[100.0, 0.0, 40.2], [0.0, 100.0, 20.7], [0.0, 0.0, 1.0]])
        for factor in (2, 3, 4):
            fine = supersampled_intrinsics(K, factor)
            np.testing.assert_allclose(scale_intrinsics_np(fine, 1 / factor, 1 / factor), K, atol=1e-12)

    def test_jpeg_changes_pixels_a_little(self):
        v, u = np.mgrid[0:32, 0:64]
        texture = 8 * np.random.default_rng(1).standard_normal((32, 64))
        smooth = np.clip(np.stack([2 * u + texture, 4 * v + texture, 100 + texture], axis=-1), 0, 255).astype(np.uint8)
        for quality in (60, 95):
            decoded = jpeg_round_trip(smooth, quality)
            assert decoded.shape == smooth.shape and (decoded != smooth).any()
            assert np.abs(decoded.astype(float) - smooth).mean() < 10.0

    def test_motion_blur_averages_along_the_motion(self):
        image = np.zeros((8, 16, 3), dtype=np.float32)
        image[:, 8:] = 1.0
        still = np.zeros((8, 16, 2))
        assert motion_blur(image, still, 1.0) is image
        sideways = np.zeros((8, 16, 2))
        sideways[..., 0] = 4.0  # 4 px per frame to the right; a half-frame shutter spans 2 px
        blurred = motion_blur(image, sideways, 0.5)  # 3 samples, at -1, 0 and +1 px
        np.testing.assert_allclose(blurred[:, 7], 1 / 3, atol=1e-6)
        np.testing.assert_allclose(blurred[:, 8], 2 / 3, atol=1e-6)
        assert blurred[0, 0, 0] == 0.0 and blurred[0, 15, 0] == 1.0

    def test_image_motion_of_a_forward_step(self):
        K = np.array([[10.0, 0.0, 4.0], [0.0, 10.0, 4.0], [0.0, 0.0, 1.0]])
        depth = np.full((9, 9), 10.0)
        step = np.eye(4)
        step[2, 3] = -1.0  # the next camera 1 m ahead: points come 1 m closer
        motion = image_motion(depth, K, np.linalg.inv(step), step)
        np.testing.assert_allclose(motion[4, 4], 0.0, atol=1e-12)  # the focus of expansion
        assert motion[4, 8, 0] > 0 and motion[4, 0, 0] < 0

    def test_sensor_without_effects_quantises(self):
        image = np.random.default_rng(2).random((4, 6, 3)).astype(np.float32)
        out = sensor(image, 0.0, (1.0, 1.0, 1.0), 0.0, np.random.default_rng(0))
        np.testing.assert_array_equal(out, np.round(image * 255).astype(np.uint8))


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("family") / "eval_004"
    settings = FamilySettings(_steady(family_settings(4)), height=24, width=80)
    manifest = generate_family_dataset(out, settings, num_scenes=1, frames_per_scene=4, num_test_scenes=1,
                                       progress=False)
    return out, settings, manifest


class TestRenderedWorld:
    def test_layout_is_the_synthetic_datasets(self, tiny_world):
        out, settings, manifest = tiny_world
        assert manifest["complete"] and manifest["counts"] == {"train": 2, "val": 2, "test": 2}
        assert manifest["synthetic"]["height"] == 24 and manifest["synthetic"]["width"] == 80
        assert read_world(out) == settings.world
        assert [d.name for d in synthetic_sequence_dirs(out)] == ["test_000"]
        assert len(read_split(out, "train")) == 2 and (out / "train_000" / "000001.jpg").is_file()
        sample = ExampleDataset(DataConfig(roots=(str(out),), height=24, width=80), "train")[0]
        assert sample["images"].shape == (3, 3, 24, 80) and sample["depth"].shape == (3, 1, 24, 80)

    def test_sequence_loads_with_exact_depth_and_rigid_poses(self, tiny_world):
        out, settings, _ = tiny_world
        sequence = load_sequence(out / "sequences" / "test_000")
        assert sequence.frames.shape == (4, 24, 80, 3) and sequence.fps == FAMILY_FPS
        assert np.isfinite(sequence.depths).all() and (sequence.depths >= 0).all()
        assert (sequence.depths > 0).mean() > 0.5 and sequence.depths.max() <= 250.0
        np.testing.assert_allclose(sequence.K, settings.intrinsics(), atol=1e-6)
        assert abs(sequence.K[0, 2] - 39.5) > 0.1 or abs(sequence.K[1, 2] - 11.5) > 0.1  # off centre
        np.testing.assert_allclose(sequence.poses[0], np.eye(4), atol=1e-12)
        R = sequence.poses[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
        assert sequence.poses[-1, 2, 3] > 1.0  # it drove forwards

    def test_same_seed_renders_the_same_pixels(self, tiny_world):
        out, settings, _ = tiny_world
        again = render_family_sequence(settings, 4, np.random.SeedSequence(settings.world.seed, spawn_key=(2, 0)))
        stored = load_sequence(out / "sequences" / "test_000")
        np.testing.assert_array_equal(again.frames, stored.frames)
        np.testing.assert_array_equal(again.depths, stored.depths)
        np.testing.assert_allclose(again.poses, stored.poses, atol=1e-9)  # poses.txt keeps 9+ digits

    def test_depth_and_poses_explain_the_next_frame(self):
        # On a static world, warping frame k into frame k+1 with the true depth and pose rebuilds
        # it far better than taking frame k as it is (what is left: JPEG, noise, exposure, blur).
        settings = FamilySettings(_steady(family_settings(1)), height=48, width=160)
        sequence = render_family_sequence(settings, 2, 11)
        images = torch.from_numpy(sequence.frames).permute(0, 3, 1, 2).float() / 255
        T_0_1 = torch.from_numpy(np.linalg.inv(sequence.poses[0]) @ sequence.poses[1]).float()[None]
        depth = torch.from_numpy(sequence.depths[1])[None, None]
        warped, mask = inverse_warp(images[:1], depth, T_0_1, torch.from_numpy(sequence.K).float()[None])
        valid = (mask[0, 0] > 0) & (depth[0, 0] > 0)
        warp_error = (warped[0] - images[1]).abs().mean(0)[valid].mean()
        still_error = (images[0] - images[1]).abs().mean(0)[valid].mean()
        assert valid.float().mean() > 0.5 and warp_error < 0.7 * still_error

    def test_the_frames_went_through_the_reduction_and_jpeg(self, monkeypatch):
        from vid2depth.data.synthetic import family

        calls = {"reduce": [], "jpeg": []}

        def spy(name, function):
            def wrapped(image, *args):
                out = function(image, *args)
                calls[name].append((image, args, out))
                return out
            return wrapped

        monkeypatch.setattr(family, "reduce", spy("reduce", reduce))
        monkeypatch.setattr(family, "jpeg_round_trip", spy("jpeg", jpeg_round_trip))
        world = _steady(family_settings(1))
        sequence = render_family_sequence(FamilySettings(world, height=24, width=80), 2, 3)
        assert len(calls["reduce"]) == len(calls["jpeg"]) == 2
        for (fine, _, reduced), (before, (quality,), after), frame in zip(calls["reduce"], calls["jpeg"],
                                                                           sequence.frames):
            assert fine.shape == (48, 160, 3) and reduced.shape == (24, 80, 3)  # rendered at 2x, reduced
            assert before is reduced and quality == world.imaging.jpeg_quality
            assert (after != before).any() and np.abs(after.astype(float) - before).mean() < 8.0
            np.testing.assert_array_equal(frame, after)


class TestCli:
    def test_synth_family_writes_the_world(self, tmp_path, capsys):
        out = tmp_path / "world"
        code = main(["synth", "--family", "eval", "--seed", "6", "--out", str(out), "--scenes", "1", "--frames",
                     "3", "--test-scenes", "1", "--height", "16", "--width", "48", "--moving-objects", "2"])
        assert code == 0 and '"test": 1' in capsys.readouterr().out
        assert read_world(out) == family_settings(6)
        assert json.loads((out / "manifest.json").read_text())["synthetic"]["world"] == family_settings(6).to_dict()
        assert load_sequence(out / "sequences" / "test_000").moving is not None

    def test_demo_world_flags_do_not_go_with_a_family(self, tmp_path, capsys):
        code = main(["synth", "--family", "eval", "--out", str(tmp_path / "x"), "--hfov", "60", "--height", "16",
                     "--width", "48"])
        err = capsys.readouterr().err
        assert code == 2 and "--hfov" in err and len(err.strip().splitlines()) == 1


def _digest(out) -> str:
    """SHA-256 over every file but the JPEG examples (whose bytes depend on the libjpeg; their
    pixels are the sequences' PNGs), PNGs by their pixels."""
    digest = hashlib.sha256()
    for path in sorted(p for p in out.rglob("*") if p.is_file() and p.suffix != ".jpg"):
        digest.update(str(path.relative_to(out)).encode())
        if path.suffix == ".png":
            with Image.open(path) as image:
                digest.update(np.asarray(image).tobytes())
        else:
            digest.update(path.read_bytes())
    return digest.hexdigest()


class TestDemoWorldUnchanged:
    """The demo's world is what it was before the family existed (main at 36e036c): these datasets'
    digests were taken there, on moving objects, a frame stride, another camera and the park."""

    @pytest.mark.parametrize("args, expected", [
        (["--scenes", "1", "--val-scenes", "1", "--test-scenes", "1", "--frames", "5", "--moving-objects", "3",
          "--every", "2", "--hfov", "60", "--camera-height", "1.4", "--camera-pitch", "-2"], "c"),
        (["--kind", "park", "--motion", "handheld", "--scenes", "1", "--val-scenes", "1", "--test-scenes", "0",
          "--frames", "6", "--seed", "2", "--exposure-jitter", "0.1", "--image-format", "png"], "b"),
    ])
    def test_demo_datasets_are_bit_identical(self, tmp_path, args, expected):
        assert main(["synth", "--out", str(tmp_path), "--height", "32", "--width", "96", *args]) == 0
        assert _digest(tmp_path) == DEMO_DIGESTS[expected]


DEMO_DIGESTS = {"b": "02222cd14d4706421112ed9f3f7a7776bcba92db9ce527761b543230b6971f38",
                "c": "e1acab1e3308c215b58ba71a09b3f27a88df4a9437fec3656b02b3de70675f05"}
