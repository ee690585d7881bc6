"""benchmarks/transfer.py: the whole benchmark on a tiny family (two training worlds, one test
world, 1 scene x 8 frames at 32x96, two recipes, one seed, 2 steps), its resume, the demo source
without training, and its aggregation and baselines on hand-made numbers.

The figures of the tiny run mean nothing; only what the outputs hold and how they relate is checked.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from bench_module import load_benchmark
from PIL import Image

from vid2depth.config import load_config

TINY = ["--recipes", "paper,vehicle", "--train-worlds", "0,1", "--test-worlds", "5", "--seeds", "0", "--steps", "2",
        "--jobs", "2", "--height", "32", "--width", "96", "--width-mult", "0.125", "--scenes", "1", "--frames", "8"]
"""The smoke run's options, but for its source: 2 recipes, one seed, 2 steps."""
FAMILY = [*TINY, "--train-on", "family"]
"""The runs trained: on the family's worlds 0 and 1 (a demo-trained run is the same code on
another folder, and two more runs would double the test's time)."""


@pytest.fixture(scope="module")
def transfer() -> ModuleType:
    return load_benchmark("transfer")


@pytest.fixture(scope="module")
def smoke(transfer: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("transfer")
    threads = torch.get_num_threads()
    try:
        return out, transfer.main(["--out", str(out), *FAMILY])
    finally:
        torch.set_num_threads(threads)  # main sets the scoring's thread count


def test_runs_results_and_tables(transfer: ModuleType, smoke: tuple[Path, dict]):
    out, summary = smoke
    keys = ["paper_family-0-1_seed0_2steps", "vehicle_family-0-1_seed0_2steps"]
    assert summary["trained"] and sorted(summary["trained"]) == sorted(keys)
    assert list(summary["runs"]) == keys
    assert json.loads((out / "transfer.json").read_text()) == json.loads(json.dumps(summary))
    baselines = summary["baselines"]
    for key, run in summary["runs"].items():
        run_dir = next((out / "runs").glob(f"*/{key}"))
        assert json.loads((run_dir / "result.json").read_text()) == run
        assert run["overrides"] == list(transfer.RECIPES[run["recipe"]])
        trained_with = load_config(run_dir / "config.yaml")
        assert trained_with.model.motion_model == ("vehicle" if run["recipe"] == "vehicle" else "free")
        assert trained_with.train.max_steps == 2 and trained_with.train.seed == 0
        trained = run["trained"]
        assert trained["steps"] == 2 and trained["train_s"] > 0 and trained["threads"] >= 1
        assert run["test_worlds"] == [5] and list(run["test"]) == ["5"]
        world = run["test"]["5"]
        # The ratios are the ATE over the baselines of that test sequence, from the run's training worlds.
        assert world["baseline_ate"] == baselines[run["source"]]["5"]["train_motion"] > 0
        assert world["own_baseline_ate"] == baselines[run["source"]]["5"]["own_motion"] > 0
        assert world["ate_ratio"] == pytest.approx(world["ate"] / world["baseline_ate"])
        assert world["ate_own_ratio"] == pytest.approx(world["ate"] / world["own_baseline_ate"])
        assert run["mean"]["ate_ratio"] == pytest.approx(world["ate_ratio"])  # one test world
        assert run["mean"]["abs_rel"] == world["depth"]["abs_rel"] > 0 and "moving_abs_rel" not in run["mean"]
        # The Abs Rel over that of a constant depth map on the same test frames.
        assert world["constant_abs_rel"] == summary["constant_depth"]["5"]["abs_rel"] > 0
        assert run["mean"]["abs_rel_ratio"] == pytest.approx(world["abs_rel"] / world["constant_abs_rel"])
    assert summary["runs"]["paper_family-0-1_seed0_2steps"]["train_worlds"] == [0, 1]
    assert [(row["recipe"], row["source"], row["rule"]) for row in summary["means"]] == [
        ("paper", "family", "2steps"), ("vehicle", "family", "2steps")]
    text = (out / "transfer.md").read_text()
    assert "## Equal steps: 2 per run" in text and "Equal wall-clock" not in text
    ratio = summary["runs"]["paper_family-0-1_seed0_2steps"]["mean"]["ate_ratio"]
    assert "| paper | family worlds 0,1 | 1 | 2 |" in text and f" | {ratio:.2f} | " in text
    assert "| vehicle | family worlds 0,1 | 1 | 2 |" in text and "the demo's street" not in text
    constant = summary["constant_depth"]["5"]
    assert 0 < constant["a1"] < 1 and f" | {constant['abs_rel']:.3f} | {constant['a1']:.3f} |" in text  # the baselines
    # What the test drive asks of the vehicle model: its direction of travel and the model's floors.
    drive = summary["test_sequences"]["5"]
    assert len(drive["travel_direction_deg"]) == 2 and set(drive["vehicle_floors"]) == {"none", "vertical", "both"}
    assert drive["vehicle_floors"]["none"] >= drive["vehicle_floors"]["vertical"] >= 0
    yaw, pitch = drive["travel_direction_deg"]
    assert f"| 5 | {yaw:+.2f}, {pitch:+.2f} | {drive['vehicle_floors']['none']:.4f} |" in text


def test_a_second_invocation_trains_nothing(transfer: ModuleType, smoke: tuple[Path, dict]):
    out, summary = smoke
    last = sorted((out / "runs").glob("*/*/checkpoints/last.pt"))
    stamps = [path.stat().st_mtime_ns for path in last]
    threads = torch.get_num_threads()
    try:
        again = transfer.main(["--out", str(out), *FAMILY])
        scored = transfer.main(["--out", str(out), *FAMILY, "--evaluate-only"])
        # The demo source too: its world and baselines, and its runs (never trained) left out.
        with_demo = transfer.main(["--out", str(out), *TINY, "--evaluate-only"])
    finally:
        torch.set_num_threads(threads)
    assert again["trained"] == [] and again["runs"] == summary["runs"]
    assert scored["trained"] == [] and scored["runs"].keys() == summary["runs"].keys()
    for key, run in scored["runs"].items():
        assert run["trained"] == summary["runs"][key]["trained"]
        assert run["mean"]["abs_rel"] == pytest.approx(summary["runs"][key]["mean"]["abs_rel"])
    assert [path.stat().st_mtime_ns for path in last] == stamps
    assert with_demo["trained"] == [] and with_demo["runs"].keys() == summary["runs"].keys()
    demo, family = with_demo["baselines"]["demo"]["5"], with_demo["baselines"]["family"]["5"]
    assert demo["train_motion"] > 0 and demo["train_motion"] != family["train_motion"]
    assert demo["own_motion"] == family["own_motion"]  # the test sequence's own, whatever trained
    text = (out / "transfer.md").read_text()
    assert "or on the demo's street world (2 training scenes × 8 frames)" in text
    assert ("| ATE, mean motion of family worlds 0,1 | ATE, mean motion of the demo's street | ATE, own mean motion | "
            "constant depth: Abs Rel | δ<1.25 |") in text


def test_the_own_source_trains_one_model_per_test_world_on_its_own_drives(transfer: ModuleType, smoke: tuple[Path, dict]):
    """`--train-on own`: a model per test world, trained on that world's own training scenes (as
    many as the family's training worlds hold together) and tested on the same test scene as every
    other source; its constant motion is the mean motion of those scenes."""
    out, family = smoke
    threads = torch.get_num_threads()
    try:
        summary = transfer.main(["--out", str(out), *TINY, "--recipes", "paper", "--train-on", "own"])
    finally:
        torch.set_num_threads(threads)
    assert summary["trained"] == ["paper_own-5_seed0_2steps"]
    run = summary["runs"]["paper_own-5_seed0_2steps"]
    assert run["source"] == "own" and run["train_worlds"] == [5] and run["test_worlds"] == [5]
    own_root = out / "data" / "eval_005_32x96_8f_2train_test"
    assert load_config(next((out / "runs").glob("*/paper_own-5_seed0_2steps")) / "config.yaml").data.roots == (
        str(own_root.resolve()),)
    # The own data's test scene is the test world's: the same pixels.
    test_root = out / "data" / "eval_005_32x96_8f_test"
    for name in ("000000.png", "000007.png"):
        own = np.asarray(Image.open(own_root / "sequences" / "test_000" / "image" / name))
        assert np.array_equal(own, np.asarray(Image.open(test_root / "sequences" / "test_000" / "image" / name)))
    own_base = summary["baselines"]["own"]["5"]
    assert run["test"]["5"]["baseline_ate"] == own_base["train_motion"] != family["baselines"]["family"]["5"]["train_motion"]
    assert own_base["own_motion"] == family["baselines"]["family"]["5"]["own_motion"]
    assert "| paper | each test world's own drives | 1 | 2 |" in (out / "transfer.md").read_text()


def test_a_run_trained_with_another_recipe_is_trained_again(transfer: ModuleType, smoke: tuple[Path, dict]):
    """A recipe changed since its run trained (here: a result.json that names other overrides):
    its figures are not the recipe's, so the run trains again; the other run is kept."""
    out, _ = smoke
    key = "paper_family-0-1_seed0_2steps"
    result_path = next((out / "runs").glob(f"*/{key}")) / "result.json"
    result = json.loads(result_path.read_text())
    result_path.write_text(json.dumps({**result, "overrides": ["model.pose_norm=none"]}))
    threads = torch.get_num_threads()
    try:
        scored = transfer.main(["--out", str(out), *FAMILY, "--evaluate-only"])
        assert key not in scored["runs"] and (result_path.parent / "trained.json").is_file()  # left out, kept
        again = transfer.main(["--out", str(out), *FAMILY])
    finally:
        torch.set_num_threads(threads)
    assert again["trained"] == [key] and again["runs"][key]["overrides"] == []
    assert json.loads(result_path.read_text())["overrides"] == []


def test_aggregate_takes_the_own_sources_worlds_of_a_seed_as_one(transfer: ModuleType):
    def result(seed: int, world: int, abs_rel: float) -> dict:
        return {"rule": "700steps", "recipe": "paper", "source": "own", "seed": seed, "key": f"{seed}-{world}",
                "trained": {"steps": 700, "train_s": 300.0 + world},
                "mean": {"abs_rel": abs_rel, "a1": 0.5, "ate_ratio": 1.0, "ate_own_ratio": 2.0}}

    [row] = transfer.aggregate([result(0, 10, 0.2), result(0, 11, 0.4), result(1, 10, 0.5), result(1, 11, 0.7)])
    assert row["seeds"] == [0, 1] and row["abs_rel"] == pytest.approx((0.45, math.sqrt(0.045)))
    assert row["train_s"] == pytest.approx((310.5, 0.0))


def test_mean_std_and_aggregate_of_hand_made_numbers(transfer: ModuleType):
    assert transfer.mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)  # sample std: sqrt((1 + 0 + 1) / 2)
    assert transfer.mean_std([0.5]) == (0.5, None)
    mean, std = transfer.mean_std([0.1, 0.4])
    assert mean == pytest.approx(0.25) and std == pytest.approx(math.sqrt(0.045))

    def result(recipe: str, seed: int, abs_rel: float, ate_ratio: float, steps: int) -> dict:
        return {"rule": "600s", "recipe": recipe, "source": "family", "seed": seed,
                "trained": {"steps": steps, "train_s": 600.0},
                "mean": {"abs_rel": abs_rel, "abs_rel_ratio": 2 * abs_rel, "a1": 0.8, "ate_ratio": ate_ratio,
                         "ate_own_ratio": 2 * ate_ratio}}

    rows = transfer.aggregate([result("paper", 0, 0.2, 1.0, 900), result("vehicle", 0, 0.3, 0.5, 700),
                               result("paper", 1, 0.4, 2.0, 1100), result("paper", 2, 0.3, 3.0, 1000)])
    assert [(row["recipe"], row["seeds"]) for row in rows] == [("paper", [0, 1, 2]), ("vehicle", [0])]
    paper, vehicle = rows
    assert paper["abs_rel"] == pytest.approx((0.3, 0.1)) and paper["ate_ratio"] == pytest.approx((2.0, 1.0))
    assert paper["ate_own_ratio"] == pytest.approx((4.0, 2.0)) and paper["steps"] == pytest.approx((1000.0, 100.0))
    assert paper["a1"] == pytest.approx((0.8, 0.0)) and "moving_abs_rel" not in paper
    assert vehicle["ate_ratio"] == (0.5, None)
    text = transfer.table(rows, {"family": "family worlds 0,1,2"})
    assert ("| paper | family worlds 0,1,2 | 3 | 1000 | 600 | 0.300 ± 0.100 | 0.60 ± 0.20 | 0.800 ± 0.000 | "
            "2.00 ± 1.00 | 4.00 ± 2.00 |") in text
    assert "| vehicle | family worlds 0,1,2 | 1 | 700 | 600 | 0.300 | 0.60 | 0.800 | 0.50 | 1.00 |" in text


def test_a_constant_depth_maps_scores_by_hand(transfer: ModuleType):
    """Median-scaled, a constant map becomes each image's median ground truth. Image 1: median 10,
    Abs Rel (2/8 + 0 + 0 + 0 + 2/12 + 20/30) / 6, and δ<1.25 for 4 of 6 pixels (10/8 = 1.25 is not
    below 1.25); image 2: exact (its unknown pixel, 0, not counted). The images' mean."""
    first = np.array([[8.0, 10.0, 12.0], [10.0, 10.0, 30.0]], dtype=np.float32)
    second = np.array([[5.0, 5.0, 0.0]], dtype=np.float32)
    scores = transfer.constant_depth_scores([first, second])
    assert scores["abs_rel"] == pytest.approx((2 / 8 + 2 / 12 + 20 / 30) / 6 / 2)
    assert scores["a1"] == pytest.approx((4 / 6 + 1) / 2)


def test_a_result_scored_before_the_constant_depth_ratio_gets_it_from_its_abs_rel(transfer: ModuleType):
    old = {"key": "k", "test": {"10": {"abs_rel": 0.3, "a1": 0.5, "ate_ratio": 1.0, "ate_own_ratio": 2.0},
                                "11": {"abs_rel": 0.6, "a1": 0.7, "ate_ratio": 3.0, "ate_own_ratio": 4.0}},
           "mean": {"abs_rel": 0.45, "a1": 0.6, "ate_ratio": 2.0, "ate_own_ratio": 3.0}}
    constant = {"10": {"abs_rel": 0.6, "a1": 0.2}, "11": {"abs_rel": 0.5, "a1": 0.3}}
    completed = transfer.with_constant_depth(old, constant)
    assert completed["test"]["11"]["constant_abs_rel"] == 0.5
    assert completed["mean"]["abs_rel_ratio"] == pytest.approx((0.3 / 0.6 + 0.6 / 0.5) / 2)
    assert completed["mean"]["abs_rel"] == pytest.approx(0.45) and completed["mean"]["ate_ratio"] == pytest.approx(2.0)
    assert "abs_rel_ratio" not in old["mean"]  # the stored result is not changed in place
    assert transfer.with_constant_depth(completed, constant) is completed


def test_own_mean_motion_of_a_steady_drive_is_exact(transfer: ModuleType):
    """A camera that moves 0.9 m forward every frame: its own mean motion is its motion (ATE 0)."""
    from vid2depth.eval.pose import ate_over_snippets

    poses = np.repeat(np.eye(4)[None], 7, axis=0)
    poses[:, 2, 3] = 0.9 * np.arange(7)
    snippets = transfer.own_mean_motion_snippets(poses)
    assert snippets.shape == (5, 3, 4, 4)
    np.testing.assert_allclose(snippets[:, :, 2, 3], [[0.0, 0.9, 1.8]] * 5)
    assert ate_over_snippets(poses, snippets)["ate_sfmlearner"]["mean"] == pytest.approx(0, abs=1e-12)


def test_configs_of_the_recipes_and_stop_rules(transfer: ModuleType, tmp_path: Path):
    """Without training: each recipe's overrides reach the config, and each stop rule sets one limit."""
    args = transfer._parse(["--out", str(tmp_path), "--budget", "600", "--steps", "700"])
    settings = transfer.demo_settings(args)
    assert (settings.height, settings.width, settings.width_mult, settings.train_scenes) == (64, 208, 0.25, 9)
    roots = [tmp_path / "a", tmp_path / "b"]
    budget, steps = transfer.StopRule("budget", 600.0), transfer.StopRule("steps", 700)
    config = transfer.run_config(settings, transfer.Run("moving-objects", "family", "family-0-1", 2, budget), roots)
    assert config.data.roots == tuple(str(root.resolve()) for root in roots)
    assert (config.train.time_budget_s, config.train.max_steps, config.train.seed) == (600.0, None, 2)
    assert config.loss.min_reprojection and config.loss.automask and config.loss.automask_margin == 0.1
    config = transfer.run_config(settings, transfer.Run("hand-held", "family", "family-0-1", 0, steps), roots)
    assert (config.train.time_budget_s, config.train.max_steps) == (None, 700)
    assert config.model.pose_input == "refined_affine_flow" and config.loss.refine_motion == 3
    recipe = lambda name: transfer.run_config(  # noqa: E731
        settings, transfer.Run(name, "demo", "demo-9scenes", 0, steps), roots)
    assert recipe("learned-intrinsics").model.learn_intrinsics and not recipe("paper").model.learn_intrinsics
    paper = recipe("paper")
    assert paper.model.motion_model == "free" and paper.loss.normalize_smoothness and paper.train.lr == 1e-3
    assert recipe("vehicle").model.motion_model == "vehicle" and recipe("vehicle").train.ema_decay == 0.99
    vehicle, both, no_mount, no_priors = (recipe(name).model for name in (
        "vehicle", "vehicle-both-mount", "vehicle-no-mount", "vehicle-no-priors"))
    assert vehicle.learn_mount and vehicle.mount_axes == "vertical" and vehicle.travel_offset == "vertical"
    assert vehicle.constant_speed
    assert both.learn_mount and both.mount_axes == "both" and both.travel_offset == "vertical" and both.constant_speed
    assert not no_mount.learn_mount and no_mount.travel_offset == "vertical" and no_mount.constant_speed
    assert not no_priors.learn_mount and no_priors.travel_offset == "none" and not no_priors.constant_speed
    car_loss, paper_loss = recipe("vehicle").loss, recipe("vehicle-paper-loss").loss
    assert (car_loss.ssim_weight, car_loss.reconstruction_weight, car_loss.smoothness_weight) == (0.85, 0.15, 0.01)
    assert (paper_loss.ssim_weight, paper_loss.reconstruction_weight, paper_loss.smoothness_weight) == (0.15, 0.85, 0.05)
    assert recipe("vehicle-paper-loss").model == vehicle and paper_loss.normalize_smoothness
    # The paper's recipe with the vehicle recipe's loss; the vehicle recipe with a free motion.
    weights = lambda loss: (loss.ssim_weight, loss.reconstruction_weight, loss.smoothness_weight,  # noqa: E731
                            loss.normalize_smoothness, loss.rotation_consistency_weight)
    assert recipe("paper-vehicle-loss").model == paper.model
    assert weights(recipe("paper-vehicle-loss").loss) == (0.85, 0.15, 0.01, True, 0.0)
    free = recipe("vehicle-free-motion")
    assert free.model.motion_model == "free" and free.model.pose_input == "affine_flow" and not free.model.learn_mount
    assert not free.model.constant_speed and free.model.travel_offset == "none"
    assert free.loss == car_loss and free.train.ema_decay == 0.99
    # The moving-objects losses on top of the vehicle recipe.
    moving = recipe("vehicle-moving-objects")
    assert moving.model == vehicle and moving.train.ema_decay == 0.99
    assert moving.loss.min_reprojection and moving.loss.automask and moving.loss.automask_margin == 0.1
    assert (moving.loss.ssim_weight, moving.loss.smoothness_weight) == (0.85, 0.01)
    with pytest.raises(SystemExit):
        transfer._parse(["--steps", "2", "--train-worlds", "0,1", "--test-worlds", "1"])  # not held out
    with pytest.raises(SystemExit):
        transfer._parse([])  # no stop rule
