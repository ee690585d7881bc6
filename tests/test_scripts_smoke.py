"""Smoke tests of `scripts/` and `benchmarks/`: every entry point run to the end on the tiniest
input it takes.

Nothing else imports these files, so without this module a renamed option or a changed library
signature breaks them silently until the next real run (scripts/moving_objects.py did, once).
Each is imported by path and its `main(argv)` called in this process: starting a Python with torch
costs ~5 s here, more than most of these runs. The figures are not checked (on 32x96 frames, a
step or two of training and one timed call they mean nothing), only that each run finishes and
returns or writes what its docstring promises.

The scripts that train share one tiny rendered street world (`world`): they all take `--out` and
find its data there, and their runs have distinct names in it.
"""

from __future__ import annotations

import importlib.util
import inspect
import json
import math
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from PIL import Image

from vid2depth.data.synthetic import load_sequence
from vid2depth.demo import pipeline
from vid2depth.eval.evaluate import synthetic_sequence_dirs
from vid2depth.training.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY_WORLD = ["--height", "32", "--width", "96", "--width-mult", "0.125", "--scenes", "1", "--frames", "8"]
"""The world's size options of the scripts that train: 1 training scene of 8 frames at 32x96."""


def load(relative: str) -> ModuleType:
    """The script or benchmark at `relative` (to the repository), imported under its own name."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(f"smoke_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Tiny convolutions on two busy cores run faster on one thread; benchmarks that set their
    own thread count are put back afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An `--out` folder holding the demo's street world at `TINY_WORLD`'s size."""
    out = tmp_path_factory.mktemp("world")
    settings = pipeline.DemoSettings(out=out, height=32, width=96, width_mult=0.125, train_scenes=1,
                                     frames_per_scene=8, workers=1, device="cpu").resolved()
    pipeline.world_dataset(settings, "street", "drive")
    return out


@pytest.fixture(scope="module")
def street_data(world: Path) -> Path:
    return world / "data" / "street_drive_32x96"


@pytest.fixture(scope="module")
def ego_motion_run(world: Path) -> dict:
    """benchmarks/ego_motion_long.py: 2 steps with a checkpoint each, and a moving average of the
    weights, so that the raw weights are evaluated too."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # module fixtures start before `one_thread`
    try:
        return load("benchmarks/ego_motion_long.py").main(
            ["--out", str(world), "--budget", "600", "--every", "1", *TINY_WORLD,
             "--set", "train.max_steps=2", "--set", "train.ema_decay=0.5"])
    finally:
        torch.set_num_threads(threads)


def test_options_doc(tmp_path: Path, capsys):
    module = load("scripts/options_doc.py")
    assert module.main(["--check"]) == 0  # docs/options.md as committed
    out = tmp_path / "options.md"
    assert module.main(["--check", "--out", str(out)]) == 1 and not out.exists()
    assert module.main(["--out", str(out)]) == 0
    assert out.read_text() == (ROOT / "docs" / "options.md").read_text()
    assert "stale" in capsys.readouterr().out


def test_synth_figure(tmp_path: Path):
    out = tmp_path / "frames.png"
    load("scripts/synth_figure.py").main(["--out", str(out), "--height", "32", "--width", "96"])
    with Image.open(out) as image:
        assert image.mode == "P"  # quantised to a palette, as committed


def test_moving_objects(world: Path, tmp_path: Path):
    rows = ["Paper's loss", "+ both", "Paper's loss, static street"]
    figure = tmp_path / "hole.png"
    results = load("scripts/moving_objects.py").main(
        ["--steps", "1", "--out", str(world), *TINY_WORLD, "--rows", ";".join(rows), "--figure", str(figure)])
    assert list(results) == rows
    assert "moving" in results["+ both"] and "moving" not in results["Paper's loss, static street"]
    assert "lead" in results["+ both"]  # the masks tell the vehicles' kinds
    assert json.loads((world / "results_1.json").read_text()).keys() == results.keys()
    assert figure.stat().st_size > 0
    # A second invocation with another recipe on the static street adds its row to the file.
    more = load("scripts/moving_objects.py").main(
        ["--steps", "1", "--out", str(world), *TINY_WORLD, "--rows", "+ both, static street"])
    assert list(more) == ["Paper's loss", "+ both", "Paper's loss, static street", "+ both, static street"]
    assert json.loads((world / "results_1.json").read_text()).keys() == more.keys()


def test_handheld_runs_and_figure(world: Path, street_data: Path, tmp_path: Path):
    figure = tmp_path / "handheld.png"
    results = load("scripts/handheld.py").main(
        ["--out", str(world), "--steps", "1", "--every", "1", "--runs", "bike-every3", *TINY_WORLD,
         "--figure", str(figure)])
    run = results["bike-every3"]
    assert run["steps"] == 1 and [row["step"] for row in run["checkpoints"]] == [1]
    assert {"rotation_error_deg", "own", "street"} <= run["chosen"].keys()
    assert json.loads((world / "handheld_1.json").read_text()) == json.loads(json.dumps(results))
    assert figure.stat().st_size > 0

    module = load("scripts/handheld.py")
    scores = module.main(["--out", str(world), "--steps", "1", "--cameras", "bike-every3", *TINY_WORLD])["bike-every3"]
    assert list(scores) == list(module.CAMERAS)
    assert scores["car (the test scene)"] == pytest.approx(run["chosen"]["street"])
    # The other cameras see the same scene: rendered with another number of training scenes (the
    # script renders one) and the car's camera, the test scene is the street data's.
    test_dirs = lambda root: synthetic_sequence_dirs(root, "test")  # noqa: E731
    again = module.generate_dataset(tmp_path / "again", module.SynthSettings(kind="street", motion="drive", height=32,
                                    width=96), num_scenes=2, frames_per_scene=8, seed=0, num_val_scenes=1,
                                    num_test_scenes=1, progress=False)
    assert again["counts"]["test"] > 0
    np.testing.assert_array_equal(load_sequence(test_dirs(tmp_path / "again")[0]).depths,
                                  load_sequence(test_dirs(street_data)[0]).depths)
    bike_camera = scores["car, the bike's camera (all three)"]
    assert bike_camera["gt_spread"] != scores["car (the test scene)"]["gt_spread"]


def test_bike_to_street(world: Path, capsys):
    """Two runs (the car and the bike with --hand-held) in two processes, 2 steps each."""
    summary = load("benchmarks/bike_to_street.py").main(
        ["--out", str(world), "--steps", "2", "--every", "1", "--seeds", "0", *TINY_WORLD])
    (row,) = summary["rows"]
    results = json.loads((world / "handheld_2.json").read_text())
    street, bike = results["street-drive-s0"], results["bike-every6-hand-held-s0"]
    assert street["steps"] == bike["steps"] == 2 and street["overrides"] == ["train.seed=0"]
    assert {"model.pose_input=refined_affine_flow", "loss.refine_motion=3"} <= set(bike["overrides"])
    assert row["ratio"] == pytest.approx(bike["chosen"]["street"]["abs_rel"] / street["chosen"]["street"]["abs_rel"])
    assert row["ratio_met"] == (row["ratio"] <= 1.3)
    assert json.loads((world / "bike_to_street_2.json").read_text())["rows"] == [row]
    assert "| 0 |" in capsys.readouterr().out


def test_handheld_parallax(capsys):
    assert load("scripts/handheld.py").main(["--parallax", "--parallax-frames", "3"]) == {}
    table = capsys.readouterr().out
    assert all(f"| {motion} |" in table for motion in ("bike", "handheld", "drive"))


def test_ego_motion_long(ego_motion_run: dict, world: Path):
    names = {(row["checkpoint"], row["weights"]) for row in ego_motion_run["rows"]}
    assert {("step_0000001.pt", "raw"), ("step_0000002.pt", "eval"), ("last.pt", "eval"), ("best.pt", "raw")} <= names
    assert ego_motion_run["baseline_ate"] > 0
    assert (world / "ego_motion_long.png").stat().st_size > 0


def test_ego_motion_long_trains_for_its_budget_not_the_demos_steps(world: Path, monkeypatch):
    # The demo stops each model after 700 steps; this benchmark's run is a wall-clock budget.
    module = load("benchmarks/ego_motion_long.py")
    seen = []

    class Stop(Exception):
        pass

    def record(config, *args, **kwargs):
        seen.append(config.train)
        raise Stop

    monkeypatch.setattr(module, "train", record)
    with pytest.raises(Stop):
        module.main(["--out", str(world), "--budget", "1800", *TINY_WORLD])
    assert seen[0].time_budget_s == 1800 and seen[0].max_steps is None


def test_ego_motion_long_motion_errors_of_exact_and_scaled_steps():
    """`motion_errors` of a circular drive: the true motions score 0; a second step 10 % longer
    than the first is a step-ratio error of log(1.1) in every snippet, and moves no direction."""
    from vid2depth.geometry.pose import pose_vec_to_mat

    module = load("benchmarks/ego_motion_long.py")
    step = pose_vec_to_mat(torch.tensor([[0.01, 0.0, 1.0, 0.0, -0.011, 0.0]], dtype=torch.float64))[0].numpy()
    poses = np.stack([np.linalg.matrix_power(step, k) for k in range(7)])
    starts = module.snippet_starts(len(poses), module.SEQ_LENGTH)
    exact = np.stack([[np.linalg.inv(poses[s + k]) @ poses[s + k + 1] for k in range(2)] for s in starts])
    errors = module.motion_errors(exact, poses)
    assert errors["step_ratio_bias"] == pytest.approx(0, abs=1e-9) and errors["direction_deg"] == pytest.approx(0, abs=1e-5)
    longer = exact.copy()
    longer[:, 1, :3, 3] *= 1.1
    errors = module.motion_errors(longer, poses)
    assert errors["step_ratio_bias"] == pytest.approx(math.log(1.1)) and errors["step_ratio_rms"] == pytest.approx(math.log(1.1))
    assert errors["direction_deg"] == pytest.approx(0, abs=1e-5)
    np.testing.assert_allclose(module.with_true_step_ratio(longer, poses), exact, atol=1e-12)
    # Pitched up by 0.002 rad more at every step (about x): the pitch bias; the direction kept.
    pitched = exact.copy()
    pitched[:, :, :3, :3] = pitched[:, :, :3, :3] @ pose_vec_to_mat(
        torch.tensor([[0.0, 0.0, 0.0, 0.002, 0.0, 0.0]], dtype=torch.float64))[0, :3, :3].numpy()
    errors = module.motion_errors(pitched, poses)
    assert errors["pitch_bias"] == pytest.approx(0.002, rel=1e-3) and errors["vertical_bias"] == pytest.approx(0, abs=1e-12)
    # The direction tilted down by 0.003 rad: the vertical bias, and no pitch.
    tilted = exact.copy()
    tz = tilted[:, :, 2, 3].copy()
    tilted[:, :, 1, 3] += 0.003 * tz
    errors = module.motion_errors(tilted, poses)
    assert errors["vertical_bias"] == pytest.approx(0.003, rel=1e-3) and errors["pitch_bias"] == pytest.approx(0, abs=1e-12)


def test_ego_motion_long_with_true_rotation_puts_back_one_component():
    """`with_true_rotation`: the true motions come back unchanged; a pitch error of a vehicle
    motion is taken out by "pitch" (with the translation turned back onto the true chord) and
    left by "yaw"."""
    from vid2depth.geometry.pose import pose_vec_to_mat
    from vid2depth.models.pose_net import vehicle_motion

    module = load("benchmarks/ego_motion_long.py")
    raw = torch.tensor([[0.0, 0.0, 0.9, 0.0, -0.011, 0.0]], dtype=torch.float64)
    step = pose_vec_to_mat(vehicle_motion(raw))[0].numpy()
    poses = np.stack([np.linalg.matrix_power(step, k) for k in range(7)])
    starts = module.snippet_starts(len(poses), module.SEQ_LENGTH)
    exact = np.stack([[np.linalg.inv(poses[s + k]) @ poses[s + k + 1] for k in range(2)] for s in starts])
    for axis in module.ROTATION_AXES:
        np.testing.assert_allclose(module.with_true_rotation(exact, poses, axis), exact, atol=1e-12)
    pitched_raw = raw.clone()
    pitched_raw[0, 3] = 0.003
    pitched = np.broadcast_to(pose_vec_to_mat(vehicle_motion(pitched_raw))[0].numpy(),
                              exact.shape).copy()
    np.testing.assert_allclose(module.with_true_rotation(pitched, poses, "pitch"), exact, atol=1e-9)
    assert np.abs(module.with_true_rotation(pitched, poses, "yaw") - exact).max() > 1e-3


@pytest.fixture(scope="module")
def learned_intrinsics_rows(world: Path) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # module fixtures start before `one_thread`
    try:
        return load("benchmarks/learned_intrinsics.py").main(
            ["--out", str(world), "--steps", "1", "--runs", "learned,gordon,wrong", *TINY_WORLD])
    finally:
        torch.set_num_threads(threads)


def test_learned_intrinsics(world: Path, learned_intrinsics_rows: dict):
    rows = learned_intrinsics_rows
    assert set(rows) == {"learned_1", "gordon_1", "wrong_1", "baseline_park"}
    assert "Gordon et al." in rows["gordon_1"]["label"]
    for name, head in (("learned_1", "global"), ("gordon_1", "features")):
        model = load_checkpoint(world / "runs" / name / "checkpoints" / "last.pt")["config"]["model"]
        assert (model["intrinsics_head"], model["focal_relative_motion"]) == (head, head == "global")
    assert rows["learned_1"]["fx"] > 0 and rows["wrong_1"]["fx"] == pytest.approx(0.8 * rows["wrong_1"]["true_fx"])
    assert "--learn-intrinsics" in (world / "learned_intrinsics.md").read_text()
    # best.pt is a file of its own (the step's validation chose it): last.pt is scored too.
    last = rows["learned_1"]["last"]
    assert last["fx"] > 0 and last["abs_rel"] > 0
    assert "(from 60 degrees), last.pt |" in (world / "learned_intrinsics.md").read_text()


def test_precision_parity(world: Path):
    results = load("benchmarks/precision_parity.py").main(["--out", str(world), "--steps", "1", *TINY_WORLD])
    assert set(results["train"]) == {"fp32", "bf16"}
    assert set(results["infer"]) == {"fp32", "bf16", "int8 (ONNX Runtime)"}
    assert json.loads((world / "parity.json").read_text()) == results


def check_rows(rows: list[dict], benchmark: str | None = None) -> None:
    """The row format that `run_all.py` tabulates."""
    assert rows
    for row in rows:
        assert {"benchmark", "metric", "value", "unit"} <= row.keys(), row
        assert benchmark is None or row["benchmark"] == benchmark


def test_bench_icp():
    rows = load("benchmarks/bench_icp.py").main(
        ["--threads", "1", "--repeats", "1", "--model-width", "0.125", "--height", "32", "--width", "96"])
    check_rows(rows)
    assert {row["benchmark"] for row in rows} == {"icp", "icp_loss", "icp_step"}
    assert "32x96" in rows[0]["notes"]


def test_bench_infer():
    rows = load("benchmarks/bench_infer.py").main(
        ["--height", "32", "--width", "96", "--model-width", "0.125", "--iterations", "1", "--batches", "1",
         "--threads", "1"])
    check_rows(rows, "infer")
    assert any("ONNX Runtime int8" in row["metric"] for row in rows)


def test_bench_train_step():
    rows = load("benchmarks/bench_train_step.py").main(["--settings", "demo", "--steps", "1", "--threads", "1"])
    check_rows(rows, "train_step")
    assert any(row["metric"].startswith("data loader") for row in rows)
    assert any(row["metric"].startswith("bf16 speed-up over fp32,") for row in rows)


def test_bench_render():
    check_rows(load("benchmarks/bench_render.py").main(["--frames", "2"]), "synth_render")


def test_bench_prepare():
    # 18 frames: every 6th keeps 3, one example.
    check_rows(load("benchmarks/bench_prepare.py").main(["--seconds", "0.6"]), "prepare_video")


def test_run_all_writes_its_table_where_told(tmp_path: Path, monkeypatch):
    run_all = load("benchmarks/run_all.py")
    tiny = {"bench_render": ["--frames", "2"], "bench_prepare": ["--seconds", "0.6"]}
    loaded = []
    real_load = run_all.load

    def load_tiny(path: Path) -> ModuleType:
        module = real_load(path)
        inspect.signature(module.main).bind()  # `make bench` calls main() with no arguments
        main = module.main
        monkeypatch.setattr(module, "main", lambda: main(tiny[path.stem]))
        loaded.append(path.stem)
        return module

    monkeypatch.setattr(run_all, "load", load_tiny)
    results = ROOT / "benchmarks" / "results.md"
    before = results.read_bytes()
    out = tmp_path / "results.md"
    assert run_all.main(["render", "prepare", "--out", str(out)]) == 0
    assert loaded == ["bench_prepare", "bench_render"]
    text = out.read_text()
    assert text.startswith("Measured ") and "| synth_render |" in text and "| prepare_video |" in text
    assert results.read_bytes() == before


def test_every_benchmark_runs_from_make_bench():
    """`make bench` (run_all.py) calls each `bench_*.py`'s main() with no arguments."""
    for path in sorted((ROOT / "benchmarks").glob("bench_*.py")):
        inspect.signature(load(f"benchmarks/{path.name}").main).bind()


def test_gpu_check_parses_and_passes_options_the_benchmarks_take():
    script = ROOT / "benchmarks" / "gpu_check.sh"
    result = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    calls = re.findall(r'"\$PY" (benchmarks/\S+\.py) ([^|\n]*)', script.read_text())
    assert {path for path, _ in calls} == {"benchmarks/bench_train_step.py", "benchmarks/bench_infer.py"}
    for path, options in calls:
        # CUDA is not needed to parse them: a renamed or removed option fails here.
        load(path)._parse(shlex.split(options))


def test_fit_synthetic(tmp_path: Path):
    """benchmarks/fit_synthetic.py: a 12-frame drive at 48x80, a 2-step fit, both inference shapes
    scored and the cloud compared, then a second call that reuses every finished step."""
    module = load("benchmarks/fit_synthetic.py")
    argv = ["--out", str(tmp_path), "--motions", "drive", "--frames", "12", "--height", "48", "--width", "80",
            "--steps", "2"]
    assert module.main(argv) == 0
    (row,) = json.loads((tmp_path / "fit_synthetic.json").read_text())["rows"]
    assert row["recipe"] == "vehicle" and row["steps"] == 2 and row["training_size"] == [48, 80]
    for shape in ("fit", "native", "squash"):
        assert row["scores"][shape]["frames"] == 12 and math.isfinite(row["scores"][shape]["abs_rel"])
    assert row["cloud"]["points_compared"] <= module.CLOUD_SAMPLE and row["cloud"]["median_distance_m"] >= 0
    assert "| drive 80x48, 12 frames | vehicle |" in (tmp_path / "fit_synthetic.md").read_text()
    checkpoint = tmp_path / "fit_drive" / "run" / "checkpoints" / "last.pt"
    before = checkpoint.stat().st_mtime_ns
    assert module.main(argv) == 0
    assert checkpoint.stat().st_mtime_ns == before
