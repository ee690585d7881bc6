"""`vid2depth demo` end to end on a tiny world, and the top-level CLI."""

from __future__ import annotations

import html
import json
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import Config, load_config
from vid2depth.demo import pipeline
from vid2depth.demo.pipeline import DemoSettings, chosen_checkpoint, scale_aligned
from vid2depth.precision import cpu_description, resolve_precision
from vid2depth.training.checkpoint import load_checkpoint

TINY = ["--budget", "2", "--scenes", "1", "--frames", "8", "--height", "32", "--width", "96",
        "--width-mult", "0.125", "--workers", "1", "--device", "cpu"]  # fmt: skip


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("synth", "prepare", "train", "evaluate", "infer", "export", "intrinsics", "demo"):
        assert command in out


def test_python_dash_m_runs_the_cli():
    result = subprocess.run([sys.executable, "-m", "vid2depth", "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.startswith("vid2depth ")


def test_demo_writes_a_complete_report(tmp_path: Path, capsys, monkeypatch):
    # The evaluation runs as on a machine with CUDA (faked): `--device cpu` must keep every
    # tensor on the CPU, which this CPU build of torch would otherwise refuse.
    evaluate = pipeline.evaluate_test_scene

    def evaluate_with_cuda_present(*args):
        with monkeypatch.context() as patch:
            patch.setattr(torch.cuda, "is_available", lambda: True)
            return evaluate(*args)

    monkeypatch.setattr(pipeline, "evaluate_test_scene", evaluate_with_cuda_present)
    assert main(["demo", "--out", str(tmp_path), *TINY]) == 0
    report = tmp_path / "report"
    for name in ("index.html", "metrics.json", "metrics.md", "depth_grid.png", "training_curves.png", "trajectory.png"):
        assert (report / name).is_file() and (report / name).stat().st_size > 0, name
    page = (report / "index.html").read_text()
    for picture in ("depth_grid.png", "training_curves.png", "trajectory.png"):
        assert f"src='{picture}'" in page
    metrics = json.loads((report / "metrics.json").read_text())
    model = metrics["experiments"]["All losses"]["depth"]["caps"]["80"]
    baseline = metrics["baseline"]["depth"]["caps"]["80"]
    assert 0 < model["abs_rel"] < 10 and 0 < baseline["abs_rel"] < 10
    assert model["count"] == baseline["count"] > 0
    assert "Train set mean" in (report / "metrics.md").read_text()
    out = capsys.readouterr().out
    assert str(report / "index.html") in out
    # TINY's 2-s cap stops the default 700 steps: said on the console, in the report and its JSON.
    cut = metrics["experiments"]["All losses"]["cut_short"]
    assert cut.startswith("warning: 'All losses' stopped at step ") and "of 700" in cut and "2 s" in cut
    assert cut in out and html.escape(cut) in page and cut in (report / "metrics.md").read_text()
    # The machine and precision that produced the figures (auto: bf16 on a CPU that has it, else fp32).
    expected = resolve_precision("auto", "cpu", (32, 96))
    assert metrics["precision"] == expected
    assert metrics["machine"] == f"{cpu_description()}, 1 thread, training precision {expected}"
    assert html.escape(metrics["machine"]) in page


def test_the_cut_short_line():
    assert pipeline.cut_short_warning("m", "max_steps", 700, 700, 900.0) is None
    assert pipeline.cut_short_warning("m", "time_budget", 700, 700, 900.0) is None  # the cap came with the last step
    assert pipeline.cut_short_warning("m", "time_budget", 10, None, 900.0) is None  # the time budget alone
    line = pipeline.cut_short_warning("m", "time_budget", 10, 700, 900.0)
    assert line.startswith("warning: 'm' stopped at step 10 of 700: the time cap of 900 s came first")


def test_the_default_demo_trains_a_fixed_number_of_steps():
    settings = DemoSettings()
    assert settings.max_steps == pipeline.DEMO_STEPS and settings.train_budget_s > settings.max_steps * pipeline.DEMO_STEP_S
    assert DemoSettings(max_steps=None).expected_minutes() == pytest.approx((settings.train_budget_s + pipeline.DEMO_OTHER_S) / 60)


def test_demo_finetune_runs_the_papers_cs_k_protocol(tmp_path: Path):
    assert main(["demo", "--out", str(tmp_path), *TINY, "--budget", "60", "--max-steps", "2", "--finetune"]) == 0
    table = (tmp_path / "report" / "metrics.md").read_text()
    rows = {
        "Park only (pre-training)": "park/hand-held",
        "Park, then street (fine-tuned)": "park/hand-held + street",
        "Street only, both budgets": "street",
        "Street only, fine-tuning budget": "street",
    }
    for row, dataset in rows.items():
        assert f"| {row} | {dataset} |" in table
    runs = tmp_path / "runs"
    fine_tuned = load_checkpoint(runs / "park__then_street__fine_tuned" / "checkpoints" / "last.pt")
    assert fine_tuned["init_from"]["path"] == str(chosen_checkpoint(runs / "park_only__pre_training"))
    assert Config.from_dict(fine_tuned["config"]).data.roots[0].endswith("street_drive_32x96")
    steps = {name: load_checkpoint(runs / name / "checkpoints" / "last.pt")["step"] for name in
             ("park_only__pre_training", "street_only__both_budgets", "street_only__fine_tuning_budget")}  # fmt: skip
    assert steps == {"park_only__pre_training": 2, "street_only__both_budgets": 4, "street_only__fine_tuning_budget": 2}
    assert fine_tuned["step"] == 2
    assert load_config(runs / "street_only__both_budgets" / "config.yaml").train.time_budget_s == 120.0


def test_the_ablation_stops_each_model_at_its_steps_and_names_no_cut(tmp_path: Path, capsys):
    assert main(["demo", "--out", str(tmp_path), *TINY, "--budget", "600", "--steps", "3", "--ablation"]) == 0
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert [e["steps"] for e in metrics["experiments"].values()] == [3, 3, 3, 3]
    assert all(e["cut_short"] is None for e in metrics["experiments"].values())
    table = (tmp_path / "report" / "metrics.md").read_text()
    assert "| All losses | street | 80 m | 3 |" in table and "warning" not in table
    for row in ("All losses", "No ICP loss", "No SSIM loss", "No principled masks"):
        assert f"| {row} |" in table
    assert "3 steps (time cap 600 s)" in capsys.readouterr().out


def test_demo_learns_the_intrinsics_when_asked(tmp_path: Path):
    assert main(["demo", "--out", str(tmp_path), *TINY, "--budget", "600", "--max-steps", "2", "--learn-intrinsics"]) == 0
    run = tmp_path / "runs" / "all_losses"
    assert load_config(run / "config.yaml").model.learn_intrinsics
    assert len(load_checkpoint(chosen_checkpoint(run))["learned_intrinsics"]) == 3


def test_demo_with_moving_objects_reports_moving_and_static_pixels(tmp_path: Path):
    assert main(["demo", "--out", str(tmp_path), *TINY, "--budget", "1", "--moving-objects", "3"]) == 0
    report = tmp_path / "report"
    table = (report / "metrics.md").read_text()
    for row in ("| All losses | moving | 80 m |", "| All losses | static | 80 m |",
                "| Train set mean (constant depth) | moving | 80 m |", "| All losses | lead | 80 m |"):
        assert row in table
    assert "Depth on moving objects" in (report / "index.html").read_text()
    regions = json.loads((report / "metrics.json").read_text())["experiments"]["All losses"]["depth"]["caps"]["80"]
    assert regions["regions"]["moving"]["count"] > 0 and 0 < regions["regions"]["static"]["abs_rel"] < 10
    assert (tmp_path / "data" / "street_drive_32x96_moving3" / "sequences" / "test_000" / "moving").is_dir()


def test_moving_ablation_rows():
    assert list(pipeline.MOVING_ABLATIONS) == ["Paper's loss", "+ min-reprojection", "+ auto-mask", "+ both",
                                               "+ both, masked 3D loss", "+ both, margin 0.1"]
    for changes in pipeline.MOVING_ABLATIONS.values():
        _ = pipeline.LossConfig(**changes)  # every row is a valid loss config


def test_a_bad_precision_switch_stops_the_demo_before_it_renders(tmp_path: Path, capsys, monkeypatch):
    monkeypatch.setenv("VID2DEPTH_CPU_BF16", "yes")
    assert main(["demo", "--out", str(tmp_path / "demo"), *TINY]) == 2
    assert "VID2DEPTH_CPU_BF16 must be 0" in capsys.readouterr().err
    assert not (tmp_path / "demo" / "data").exists()


def test_bad_settings_are_refused(capsys):
    assert main(["demo", "--budget", "0"]) == 2
    assert "budget" in capsys.readouterr().err
    assert main(["demo", "--steps", "-1"]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="choose one of"):
        DemoSettings(ablation=True, cross_domain=True)
    with pytest.raises(ValueError, match="choose one of"):
        DemoSettings(cross_domain=True, finetune=True)
    assert main(["demo", "--moving-objects", "-1"]) == 2
    assert "--moving-objects" in capsys.readouterr().err


def test_scale_alignment_recovers_a_scaled_trajectory():
    truth = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1).numpy()
    truth[:, 2, 3] = [0.0, 1.0, 2.0, 3.0, 4.0]
    shrunk = truth.copy()
    shrunk[:, :3, 3] *= 0.01
    assert abs(scale_aligned(shrunk, truth)[:, 2, 3] - truth[:, 2, 3]).max() < 1e-12


def test_training_curves_plot_the_validation_error(tmp_path: Path, monkeypatch):
    import vid2depth.demo.report as report

    run = tmp_path / "run"
    run.mkdir()
    (run / "train_log.jsonl").write_text('{"step": 1, "total": 1.0}\n{"step": 2, "total": 0.5}\n')
    (run / "metrics.jsonl").write_text('{"step": 2, "val": {"abs_rel": 0.3}}\n{"step": 4, "val": {"abs_rel": 0.2}}\n')
    plotted = []
    original = report.plt.Axes.plot

    def recording_plot(self, *args, **kwargs):
        plotted.append((args, kwargs.get("label")))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(report.plt.Axes, "plot", recording_plot)
    report.plot_training_curves(run, tmp_path / "curves.png")
    assert ((2, 4), (0.3, 0.2)) in [(tuple(a[0]), tuple(a[1])) for a, _ in plotted if len(a) == 2]
    assert (tmp_path / "curves.png").stat().st_size > 0


# The report page in a real browser (headless Chromium): every picture loads, no link is broken.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Run after the page's load event; writes each picture's state into the DOM that --dump-dom prints.
IMAGE_CHECK = """<script>window.addEventListener('load', () => {
  const out = document.createElement('pre'); out.id = 'image-check';
  out.textContent = [...document.images].map(i => i.getAttribute('src') + '=' + (i.complete && i.naturalWidth > 0)).join('\\n');
  document.body.appendChild(out);
});</script>"""


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.links: list[str] = []
        self.image_states: list[str] = []
        self._in_check = False

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag in ("a", "link") and attrs.get("href"):
            self.links.append(attrs["href"])
        if tag == "img" and attrs.get("src"):
            self.links.append(attrs["src"])
        self._in_check = tag == "pre" and attrs.get("id") == "image-check"

    def handle_data(self, data):
        if self._in_check:
            self.image_states += [line for line in data.splitlines() if line.strip()]

    def handle_endtag(self, tag):
        self._in_check = False


def _chromium(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    profile = tmp_path / f"profile{len(list(tmp_path.glob('profile*')))}"
    profile.mkdir()
    return subprocess.run(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=120, check=True)


def test_report_page_in_headless_chromium(tmp_path):
    if shutil.which("chromium") is None:
        pytest.skip("chromium is not installed: `make install-test` installs Debian's package as root "
                    "(apt-get install chromium), which was not possible on this machine")
    assert main(["demo", "--out", str(tmp_path / "demo"), *TINY]) == 0
    report = tmp_path / "demo" / "report"
    page = report / "index.html"

    shot = tmp_path / "shot.png"
    _chromium(tmp_path, f"--screenshot={shot}", "--window-size=1200,2400", page.as_uri())
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (2400, 1200, 3)
    assert pixels.std() > 10  # not a blank or error page

    # A copy of the page beside it (same relative paths) with the check script added.
    probe = report / "_browser_check.html"
    probe.write_text(page.read_text().replace("</body>", IMAGE_CHECK + "</body>"))
    try:
        dom = _chromium(tmp_path, "--dump-dom", probe.as_uri()).stdout
    finally:
        probe.unlink()
    refs = _References()
    refs.feed(dom)
    # The check itself can fail: a page beside it with a picture that is not there.
    control = report / "_control.html"
    control.write_text("<html><body><img src='missing.png'>" + IMAGE_CHECK + "</body></html>")
    try:
        control_refs = _References()
        control_refs.feed(_chromium(tmp_path, "--dump-dom", control.as_uri()).stdout)
    finally:
        control.unlink()
    assert control_refs.image_states == ["missing.png=false"]
    expected = {line.split("=")[0] for line in refs.image_states}
    assert {"depth_grid.png", "training_curves.png", "trajectory.png"} <= expected
    assert all(line.endswith("=true") for line in refs.image_states), refs.image_states
    local = [href for href in refs.links if "://" not in href and not href.startswith(("#", "data:", "mailto:"))]
    broken = [href for href in local if not (report / href.split("#")[0]).is_file()]
    assert not broken and all(not href.startswith("http") for href in refs.links), (broken, refs.links)


def test_street_models_get_the_vehicle_recipe_and_the_park_worlds_the_papers(tmp_path: Path) -> None:
    """`--motion-model vehicle` (the default) is `VEHICLE` on every street-only model; `free`, and
    `--cross-domain` / `--finetune` (a hand-held world, one architecture to fine-tune), the paper's."""
    from vid2depth.config import VEHICLE

    def models(**changes) -> set[tuple]:
        settings = DemoSettings(out=tmp_path, **changes).resolved()
        experiment = pipeline.Experiment(tmp_path / "data", "street")
        config = pipeline.experiment_config(settings, experiment)
        return {(config.model.motion_model, config.model.pose_input, config.model.constant_speed,
                 config.model.travel_offset, config.loss.rotation_consistency_weight, config.train.ema_decay)}

    car = Config().with_overrides(list(VEHICLE))
    assert models() == models(ablation=True) == {(car.model.motion_model, car.model.pose_input, True, "vertical", 1.0, 0.99)}
    assert car.model.motion_model == "vehicle"
    settings = DemoSettings(out=tmp_path).resolved()
    street = pipeline.Experiment(tmp_path / "data", "street")
    assert pipeline.experiment_config(settings, street).model.learn_mount
    learned = pipeline.experiment_config(DemoSettings(out=tmp_path, learn_intrinsics=True).resolved(), street)
    assert learned.model.learn_intrinsics and not learned.model.learn_mount  # vid2depth.config.vehicle_recipe
    paper = {("free", "stack", False, "none", 0.0, None)}
    assert models(motion_model="free") == models(cross_domain=True) == models(finetune=True) == paper
    with pytest.raises(ValueError, match="--motion-model"):
        DemoSettings(motion_model="car")
