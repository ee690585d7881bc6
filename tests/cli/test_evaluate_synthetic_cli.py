import json

import numpy as np
import pytest

from eval_cli_checkpoint import write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import main
from vid2depth.data.synthetic import SynthSettings, generate_dataset, load_sequence
from vid2depth.data.synthetic.scene import VEHICLE_KINDS
from vid2depth.eval.evaluate import evaluate_synthetic_depth_predictions, synthetic_sequence_dirs

FRAMES = 5


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, SynthSettings(height=32, width=64), num_scenes=1, frames_per_scene=FRAMES,
                     num_val_scenes=1, num_test_scenes=2, write_videos=True, progress=False)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def test_sequence_dirs(world):
    assert [p.name for p in synthetic_sequence_dirs(world)] == ["test_000", "test_001"]
    assert [p.name for p in synthetic_sequence_dirs(world, "val")] == ["val_000"]
    assert synthetic_sequence_dirs(world / "sequences" / "train_000") == [world / "sequences" / "train_000"]
    with pytest.raises(ValueError, match="split"):
        synthetic_sequence_dirs(world, "holdout")
    with pytest.raises(FileNotFoundError, match="neither"):
        synthetic_sequence_dirs(world / "sequences")


def test_ground_truth_predictions_score_perfectly(world):
    depths = np.concatenate([load_sequence(p).depths for p in synthetic_sequence_dirs(world)])
    preds = np.where(depths > 0, depths * 0.37, 1.0)  # true up to scale; sky pixels are masked anyway
    results = evaluate_synthetic_depth_predictions(world, preds)
    m = results["caps"]["80"]
    assert m["count"] == 2 * FRAMES and m["abs_rel"] == pytest.approx(0, abs=1e-6) and m["a1"] == 1.0
    assert m["scale_median"] == pytest.approx(1 / 0.37, rel=1e-5)
    with pytest.raises(ValueError, match="3 predictions for 10 frames"):
        evaluate_synthetic_depth_predictions(world, preds[:3])


def test_cli_depth_and_pose(world, checkpoint, tmp_path, capsys):
    assert main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--synthetic", str(world),
                 "--json", str(tmp_path / "d.json")]) == 0
    assert "| vid2depth | 80 m |" in capsys.readouterr().out
    depth = json.loads((tmp_path / "d.json").read_text())
    assert depth["count"] == 2 * FRAMES and np.isfinite(depth["caps"]["50"]["abs_rel"])
    assert main(["evaluate", "pose", "--checkpoint", str(checkpoint), "--synthetic", str(world),
                 "--json", str(tmp_path / "p.json")]) == 0
    pose = json.loads((tmp_path / "p.json").read_text())
    assert sorted(pose) == ["test_000", "test_001"]
    assert pose["test_000"]["num_snippets"] == FRAMES - 2 and pose["test_000"]["ate_sfmlearner"]["mean"] > 0


def test_cli_predictions_file(world, tmp_path, capsys):
    depths = np.concatenate([load_sequence(p).depths for p in synthetic_sequence_dirs(world, "val")])
    np.save(tmp_path / "pred.npy", np.where(depths > 0, depths, 1.0))
    assert main(["evaluate", "depth", "--predictions", str(tmp_path / "pred.npy"), "--synthetic", str(world),
                 "--split", "val"]) == 0
    assert "| vid2depth | 80 m | 0.000 | 0.000 | 0.000 | 0.000 | 1.000 | 1.000 | 1.000 |" in capsys.readouterr().out
    assert main(["evaluate", "depth", "--predictions", str(tmp_path / "pred.npy"), "--synthetic", str(world),
                 "--test-files", "x.txt"]) == 2
    assert "--test-files applies to --kitti-root only" in capsys.readouterr().err


def test_infer_on_synthetic_video(world, checkpoint, tmp_path):
    video = world / "sequences" / "test_000" / "video.mp4"
    out = tmp_path / "out"
    assert main(["infer", str(video), "--checkpoint", str(checkpoint), "--output", str(out), "--ply-frame", "2"]) == 0
    assert len(list((out / "depth").glob("*.npy"))) == FRAMES
    assert (out / "depth.mp4").is_file() and (out / "cloud_frame_000002.ply").is_file()
    assert len((out / "trajectory_kitti.txt").read_text().splitlines()) == FRAMES


@pytest.fixture(scope="module")
def moving_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("moving")
    generate_dataset(root, SynthSettings(height=32, width=64, moving_objects=3), num_scenes=1, frames_per_scene=3,
                     num_test_scenes=1, progress=False)
    return root


def test_moving_and_static_pixels_are_scored_apart(moving_world):
    sequence = load_sequence(moving_world / "sequences" / "test_000")
    assert sequence.moving.any()
    # Truth everywhere but the vehicles, which are predicted twice too far (the "hole").
    preds = np.where(sequence.moving, 2.0 * sequence.depths, sequence.depths) + (sequence.depths == 0)
    m = evaluate_synthetic_depth_predictions(moving_world, preds)["caps"]["80"]
    moving, static = m["regions"]["moving"], m["regions"]["static"]
    # Median scaling over the whole image keeps scale 1 while the vehicles are a minority.
    assert m["scale_median"] == pytest.approx(1.0)
    assert static["abs_rel"] == pytest.approx(0.0, abs=1e-6) and static["a1"] == 1.0
    assert moving["abs_rel"] == pytest.approx(1.0, rel=1e-5) and moving["median_ratio"] == pytest.approx(2.0)
    assert moving["a1"] == 0.0


def test_each_vehicle_kind_is_scored_apart(moving_world):
    # Only the lead cars predicted twice too far: their region shows it, the other kinds do not.
    sequence = load_sequence(moving_world / "sequences" / "test_000")
    lead = sequence.vehicle_kind == VEHICLE_KINDS.index("lead")
    assert lead.any()
    preds = np.where(lead, 2.0 * sequence.depths, sequence.depths) + (sequence.depths == 0)
    regions = evaluate_synthetic_depth_predictions(moving_world, preds)["caps"]["80"]["regions"]
    assert set(regions) == {"moving", "static", *VEHICLE_KINDS}
    assert regions["lead"]["median_ratio"] == pytest.approx(2.0) and regions["lead"]["a1"] == 0.0
    assert regions["lead"]["count"] == int(lead.any(axis=(1, 2)).sum())
    others = [kind for kind in VEHICLE_KINDS if kind != "lead" and regions[kind]["count"]]
    assert others  # the test scene shows an oncoming or crossing vehicle too
    for kind in others:
        assert regions[kind]["median_ratio"] == pytest.approx(1.0) and regions[kind]["abs_rel"] < 1e-6


def test_cli_prints_the_region_table(moving_world, checkpoint, capsys, world):
    assert main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--synthetic", str(moving_world)]) == 0
    out = capsys.readouterr().out
    assert "| vid2depth | moving | 80 m |" in out and "| vid2depth | static | 80 m |" in out
    assert main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--synthetic", str(world)]) == 0
    assert "| moving |" not in capsys.readouterr().out  # a static world has no masks, so no table


def test_cli_precision(world, checkpoint, tmp_path):
    abs_rel = {}
    for name in ("fp32", "bf16"):
        assert main(["evaluate", "depth", "--checkpoint", str(checkpoint), "--synthetic", str(world),
                     "--precision", name, "--json", str(tmp_path / f"{name}.json")]) == 0
        abs_rel[name] = json.loads((tmp_path / f"{name}.json").read_text())["caps"]["80"]["abs_rel"]
    assert abs_rel["bf16"] != abs_rel["fp32"] and abs_rel["bf16"] == pytest.approx(abs_rel["fp32"], rel=0.02)
