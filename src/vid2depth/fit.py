"""`vid2depth fit`: depth, camera motion and a fused point cloud of a user's own video, in one call.

A fit runs four stages into one output folder, each a part of the library a user could run alone:

1. **prepare** (`vid2depth.data.video.prepare_video`, as `prepare video --every auto`): each input
   becomes training examples at the frame stride its measured parallax asks for. The same
   measurement tells a car's drive from a hand-held shake (`vid2depth.data.parallax`).
2. **train** (`vid2depth.training.trainer.train`): the recipe that measurement points to
   (`choose_recipe`), with learned intrinsics when nobody gave the camera, for a time or step
   budget, at a frame size and network width chosen for the device (`choose_frame_size`).
3. **infer** (`vid2depth.eval.infer.infer_to_files`): depth for every frame at the input's own
   aspect (never squashed), the trajectory at the training stride, and one fused point cloud.
4. **report**: `report.html` with the pictures, the choices, the training curve and warnings.

Everything the fit chose and measured is written to ``fit.json``; `--resume` reads it back and
continues the training where it stopped, then infers again.
"""

from __future__ import annotations

import dataclasses
import html
import json
import math
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from vid2depth.config import (
    HAND_HELD,
    VEHICLE,
    Config,
    DataConfig,
    LossConfig,
    ModelConfig,
    TrainConfig,
    vehicle_recipe,
)

RECIPES: dict[str, tuple[str, ...]] = {"paper": (), "vehicle": VEHICLE, "hand-held": HAND_HELD}
"""What `--recipe` may name: the paper's config, `train --vehicle`'s and `train --hand-held`'s."""
DRIVING_RECIPE = "vehicle"
"""The recipe of a video that does not look hand-held: on the eval family of worlds at 700 steps,
trained on three worlds and tested on three others, its depth scored 0.76 +- 0.06x a constant
map's Abs Rel and its ego-motion 0.89 +- 0.03x the constant-motion baseline (three seeds), against
the paper config's 0.93x and 1.40 +- 0.48x; trained on a test world's own drives (one known camera,
with the paper's loss weights, the recipe's until 2026-12-25), its ego-motion scored 1.38 +- 0.44x,
and 3.18 +- 0.55x without its mount (as a fit that learns the camera runs it), against 7.19x for
the paper's config (seed 0) (docs/transfer.md, "Figures"); on a synthetic drive its fit learns
depth (README). It has no moving-objects losses: on the family's static worlds they cost it 12 % of
its depth (0.85x against 0.76x, three seeds), with three vehicles a scene they gained 8 %
(docs/transfer.md, "Without traffic")."""
CPU_FRAME_PIXELS = 64 * 208
"""Training pixels per frame on a CPU: the demo's 64x208, which its recipes were measured at."""
GPU_FRAME_PIXELS = 128 * 416
"""Training pixels per frame on a GPU: the paper's 128x416."""
CPU_WIDTH_MULT = 0.25
"""Depth-network width on a CPU (the demo's): a quarter of the channels, about 8x fewer operations."""
GPU_WIDTH_MULT = 1.0
"""Depth-network width on a GPU: the paper's network."""
CROPS_ASPECT = 208 / 64
"""With known intrinsics, frames taller than this aspect (width / height) by `CROPS_TALLER` are
trained on the release's three full-width crops at this aspect, as the paper trained its bike videos."""
CROPS_TALLER = 1.15
"""How much taller than `CROPS_ASPECT` a frame must be to be cropped rather than trained whole."""
SIZE_MULTIPLE = 8
"""Training frame sizes are multiples of 2^(loss scales - 1) = 8 (`config.frame_size_problem`)."""
DEFAULT_BUDGET_S = 600.0
"""Training seconds when neither `--budget` nor `--steps` is given."""
FIT_FILE = "fit.json"
RUN_DIR = "run"
DATA_DIR = "data"
STAGES = ("prepare", "train", "infer", "report")


@dataclass(frozen=True)
class FitSettings:
    """What `vid2depth fit` was asked to do. None means "choose" (and the choice is printed)."""

    inputs: tuple[Path, ...]
    out: Path
    budget_s: float | None = None
    """Training seconds (`train.time_budget_s`); with `steps` the first reached stops."""
    steps: int | None = None
    """Training steps (`train.max_steps`)."""
    recipe: str | None = None
    """One of `RECIPES`; None picks by `choose_recipe`."""
    intrinsics: tuple[float, float, float, float] | None = None
    """fx, fy, cx, cy of the input frames in pixels."""
    hfov_deg: float | None = None
    every: int | None = None
    """Frame stride; None measures it per input (`prepare video --every auto`)."""
    height: int | None = None
    width: int | None = None
    width_mult: float | None = None
    lr: float = 1e-3
    device: str | None = None
    """"cpu", "cuda", "cuda:N"; None: CUDA when available."""
    precision: str = "auto"
    seed: int = 0
    shape: str = "native"
    """Inference shape (`vid2depth.eval.infer.INFER_SHAPES`)."""
    cloud_every: int = 1
    """Fuse every k-th frame of the trajectory (which is at the training stride) into the cloud."""
    overrides: tuple[str, ...] = ()
    """`--set GROUP.FIELD=VALUE` items, applied last."""
    resume: bool = False
    init_from: Path | None = None
    overwrite: bool = False
    workers: int | None = None
    progress: bool = True


@dataclass
class FitResult:
    """What a fit did; the same as ``fit.json``."""

    out: Path
    record: dict = field(default_factory=dict)


# --- choices ----------------------------------------------------------------------------------


def training_device(requested: str | None) -> str:
    """The device a fit trains on: the one asked for, else CUDA when available, else the CPU."""
    import torch

    if requested:
        return requested
    return "cuda" if torch.cuda.is_available() else "cpu"


def choose_frame_size(input_height: int, input_width: int, device: str, crops: bool) -> tuple[int, int]:
    """Training frame size: `CROPS_ASPECT` when the frames are cropped, else the input's own aspect,
    with about the device's pixel budget (`CPU_FRAME_PIXELS`, `GPU_FRAME_PIXELS`), each side a
    multiple of `SIZE_MULTIPLE`: of the four nearest sizes, the one whose aspect and pixel count
    are closest (the aspect weighted twice).

    >>> choose_frame_size(720, 1280, "cpu", crops=False)
    (88, 152)
    >>> choose_frame_size(375, 1242, "cpu", crops=False)
    (64, 208)
    >>> choose_frame_size(72, 128, "cpu", crops=False)  # never larger than the input
    (72, 128)
    """
    pixels = GPU_FRAME_PIXELS if str(device).startswith("cuda") else CPU_FRAME_PIXELS
    aspect = CROPS_ASPECT if crops else input_width / input_height
    # Never more pixels than the input has (crops: than one crop has): upsampling adds no detail.
    pixels = min(pixels, input_width * (input_width / aspect))
    height, width = math.sqrt(pixels / aspect), math.sqrt(pixels * aspect)

    def around(x: float) -> list[int]:
        low = max(1, math.floor(x / SIZE_MULTIPLE)) * SIZE_MULTIPLE
        return [low, low + SIZE_MULTIPLE]

    def cost(size: tuple[int, int]) -> float:
        # The aspect counts twice the pixel count: a squashed frame is a different camera.
        h, w = size
        return 2 * abs(math.log(w / h / aspect)) + abs(math.log(h * w / pixels))

    return min(((h, w) for h in around(height) for w in around(width)), key=cost)


def use_crops(input_height: int, input_width: int, intrinsics_known: bool) -> bool:
    """Whether to train on the release's three full-width crops (`prepare video --crops three`).

    Only for known intrinsics: a learned camera (`model.learn_intrinsics`) is one matrix for all
    training frames, but the upper, middle and lower crops of one frame have principal points
    rows apart, so no one matrix fits them. A frame close to the training aspect is trained whole.
    """
    return intrinsics_known and input_width / input_height * CROPS_TALLER < CROPS_ASPECT


def choose_recipe(motion: dict[str, dict]) -> tuple[str, str]:
    """The recipe for the measured motion of the inputs, and why.

    `motion` maps each prepared stream to its `auto_every` report (manifest ``every_auto``). Any
    stream that `looks_hand_held` makes the fit hand-held (the recipe also trains a steadier
    video well enough; the vehicle's would model a hand-held camera as a car); otherwise it is
    `DRIVING_RECIPE`.
    """
    if not motion:
        return DRIVING_RECIPE, "no motion was measured (a fixed --every): the driving recipe"
    lines = []
    hand_held = False
    for name, report in motion.items():
        k = str(report["every"])
        turn, parallax = report["turn_px"].get(k, float("nan")), report["parallax_px"].get(k, float("nan"))
        hand_held |= bool(report["hand_held"])
        lines.append(f"{name}: at stride {k} the turn moves the image {turn:.1f} px, the parallax {parallax:.1f} px")
    if hand_held:
        return "hand-held", "the camera turns as much as it travels (" + "; ".join(lines) + ")"
    return DRIVING_RECIPE, "the camera travels more than it turns, as a car's (" + "; ".join(lines) + ")"


def camera_warnings(choices: dict, motion: dict[str, dict]) -> list[str]:
    """What the user should know of the camera a fit learns. A camera that hardly turns (no input
    `looks_hand_held` in `motion`, the `auto_every` reports) leaves the focal length undetermined
    (docs/findings.md, "Learned intrinsics"; on the synthetic drive of benchmarks/fit_synthetic.py
    it learned 44.5 degrees for a true 81). Median-scaled depth does not depend on it; the cloud's
    proportions and the turns do. Nothing is said where the motion was not measured (a fixed --every)."""
    if not choices.get("learn_intrinsics") or not motion or any(r["hand_held"] for r in motion.values()):
        return []
    return ["the camera is learned from a video that hardly turns, which does not determine its focal "
            "length: the depth maps are unaffected, but the point cloud's proportions and the trajectory's "
            "turns follow the learned field of view; give --hfov DEG (or --intrinsics) for a faithful cloud"]


# --- inputs ------------------------------------------------------------------------------------


def first_frame(path: Path) -> tuple[np.ndarray, str]:
    """The first frame of a video file or a folder (of images, or of videos) and where it came from."""
    from vid2depth.data.video import IMAGE_SUFFIXES, VIDEO_SUFFIXES
    from vid2depth.eval.infer import read_image

    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: the folder holds no images or videos "
                             f"({', '.join(IMAGE_SUFFIXES + VIDEO_SUFFIXES)})")
        path = files[0]
    if not path.exists():
        raise FileNotFoundError(f"{path}: input does not exist")
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return read_image(path), str(path)
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"{path}: not a video ({', '.join(VIDEO_SUFFIXES)}) or a folder of images")
    import av

    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                return frame.to_ndarray(format="rgb24"), str(path)
    except (av.FFmpegError, IndexError) as error:
        raise ValueError(f"{path}: not a readable video ({error})") from None
    raise ValueError(f"{path}: the video has no frames")


def input_names(inputs: Sequence[Path]) -> list[str]:
    """A distinct folder name for each input: its file or folder name without the suffix."""
    names: list[str] = []
    for path in inputs:
        base = Path(path).stem or "input"
        name, n = base, 2
        while name in names:
            name, n = f"{base}_{n}", n + 1
        names.append(name)
    return names


def camera_of(settings: FitSettings, path: Path, image: np.ndarray, source: str):
    """The `CameraSpec` of an input: `--intrinsics`, `--hfov`, the images' EXIF focal length, or
    unknown (then learned)."""
    from vid2depth.data.video import camera_spec

    if settings.intrinsics is not None or settings.hfov_deg is not None:
        return camera_spec(settings.intrinsics, None, settings.hfov_deg)
    if Path(path).is_dir():
        spec = camera_spec(allow_exif=True)
        try:
            spec.resolve(image.shape[0], image.shape[1], source)
            return spec
        except ValueError:
            pass  # no usable EXIF focal length: learn the camera
    return camera_spec(unknown=True)


# --- the fit -----------------------------------------------------------------------------------


def _say(message: str) -> None:
    tqdm.write(f"vid2depth fit: {message}", file=sys.stderr)


def _check_settings(settings: FitSettings) -> None:
    from vid2depth.eval.infer import INFER_SHAPES

    if not settings.inputs:
        raise ValueError("give at least one video or image folder")
    for path in settings.inputs:
        if not Path(path).exists():
            raise FileNotFoundError(f"{path}: input does not exist")
    if settings.budget_s is not None and not (math.isfinite(settings.budget_s) and settings.budget_s > 0):
        raise ValueError(f"--budget must be a positive number of seconds, got {settings.budget_s}")
    if settings.steps is not None and settings.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {settings.steps}")
    if settings.recipe is not None and settings.recipe not in RECIPES:
        raise ValueError(f"--recipe must be one of {', '.join(RECIPES)}, got {settings.recipe!r}")
    if settings.every is not None and settings.every < 1:
        raise ValueError(f"--every must be >= 1, got {settings.every}")
    if settings.cloud_every < 1:
        raise ValueError(f"--cloud-every must be >= 1, got {settings.cloud_every}")
    if settings.shape not in INFER_SHAPES:
        raise ValueError(f"--shape must be one of {', '.join(INFER_SHAPES)}, got {settings.shape!r}")
    if (settings.height is None) != (settings.width is None):
        raise ValueError("give --height and --width together")
    for name, value in (("--height", settings.height), ("--width", settings.width)):
        if value is not None and (value < SIZE_MULTIPLE or value % SIZE_MULTIPLE):
            raise ValueError(f"{name} must be a positive multiple of {SIZE_MULTIPLE}, got {value}")
    if settings.hfov_deg is not None and not 0 < settings.hfov_deg < 180:
        raise ValueError(f"--hfov must be in (0, 180) degrees, got {settings.hfov_deg}")
    if settings.resume and settings.init_from is not None:
        raise ValueError("give --resume or --init-from, not both")
    if settings.init_from is not None and not Path(settings.init_from).is_file():
        raise FileNotFoundError(f"{settings.init_from}: --init-from checkpoint not found")


def _start(settings: FitSettings) -> dict | None:
    """The earlier fit's record for `--resume`; refuses to mix a new fit into an old one."""
    out = Path(settings.out)
    record_path = out / FIT_FILE
    if settings.resume:
        if not record_path.is_file():
            raise FileNotFoundError(f"{record_path}: nothing to resume (no earlier fit in {out})")
        record = json.loads(record_path.read_text())
        given = [str(Path(p).resolve()) for p in settings.inputs]
        if given != record["inputs"]:
            raise ValueError(f"{out}: the fit there is of {', '.join(record['inputs'])}, not of {', '.join(given)}; "
                             f"give the same inputs to --resume it")
        return record
    if out.exists() and any(out.iterdir()):
        if not settings.overwrite:
            raise ValueError(f"{out}: the folder is not empty; pass --resume to continue the fit in it, "
                             f"--overwrite to start it over, or choose another --out")
        # The fit's own outputs only: whatever else the user keeps there stays.
        earlier = json.loads((out / FIT_FILE).read_text()) if (out / FIT_FILE).is_file() else {}
        names = input_names([Path(p) for p in earlier.get("inputs", [])]) + input_names(list(settings.inputs))
        for name in (FIT_FILE, RUN_DIR, DATA_DIR, "report.html", "report", "intrinsics.txt", *names):
            target = out / name
            if any(Path(p).resolve().is_relative_to(target.resolve()) for p in settings.inputs):
                raise ValueError(f"{target}: --overwrite would delete an input; choose another --out")
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    return None


def _write_record(out: Path, record: dict) -> None:
    from vid2depth.fileio import atomic_write

    text = (json.dumps(record, indent=2, default=str) + "\n").encode()
    atomic_write(out / FIT_FILE, lambda handle: handle.write(text))


def fit(settings: FitSettings) -> FitResult:
    """Run a whole fit (module docstring) and return its record."""
    _check_settings(settings)
    from vid2depth.fileio import check_writable

    check_writable(settings.out, "--out")
    earlier = _start(settings)
    if earlier is not None:
        settings = resumed_settings(settings, earlier)
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    bar = tqdm(total=len(STAGES), desc="fit", unit="stage", disable=not settings.progress, position=0,
               bar_format="{desc}stage {n_fmt}/{total_fmt} |{bar}| {elapsed}")
    record = earlier if earlier is not None else {"inputs": [str(Path(p).resolve()) for p in settings.inputs]}
    record.setdefault("timings_s", {})
    record["warnings"] = []
    try:
        inputs = [Path(p) for p in record["inputs"]]
        names = input_names(inputs)

        bar.set_description("fit (prepare)")
        t = time.monotonic()
        prepared = _prepare(settings, inputs, names, out, earlier)
        record.update(prepared)
        record["timings_s"]["prepare"] = round(time.monotonic() - t, 1)
        record["warnings"] += camera_warnings(record["choices"], record["motion"])
        for warning in record["warnings"]:
            _say(warning)
        _write_record(out, record)
        bar.update()

        bar.set_description("fit (train)")
        t = time.monotonic()
        record["training"] = _train(settings, record, out)
        record["timings_s"]["train"] = record["timings_s"].get("train", 0.0) + round(time.monotonic() - t, 1)
        if record["training"].get("collapse_warning"):
            record["warnings"].append(record["training"]["collapse_warning"])
        _write_record(out, record)
        bar.update()

        bar.set_description("fit (infer)")
        t = time.monotonic()
        record["outputs"] = _infer(settings, record, names, out)
        record["timings_s"]["infer"] = round(time.monotonic() - t, 1)
        _write_record(out, record)
        bar.update()

        bar.set_description("fit (report)")
        record["timings_s"]["total"] = round(time.monotonic() - started, 1)
        record["report"] = str(write_report(out, record))
        _write_record(out, record)
        bar.update()
    finally:
        bar.close()
    return FitResult(out, record)


def _prepare(settings: FitSettings, inputs: list[Path], names: list[str], out: Path, earlier: dict | None) -> dict:
    """Stage 1: examples of every input at its stride; the choices that follow from them."""
    from vid2depth.choices import default_workers
    from vid2depth.data.prepare import PrepareSettings
    from vid2depth.data.video import prepare_video

    if earlier is not None:
        choices = earlier["choices"]
    else:
        device = training_device(settings.device)
        frames = [first_frame(p) for p in inputs]
        in_h, in_w = frames[0][0].shape[:2]
        cameras = [camera_of(settings, p, image, source) for p, (image, source) in zip(inputs, frames)]
        known = all(c.known for c in cameras)
        crops = use_crops(in_h, in_w, known)
        if settings.height is not None:
            height, width = settings.height, settings.width
        else:
            height, width = choose_frame_size(in_h, in_w, device, crops)
        width_mult = settings.width_mult if settings.width_mult is not None else (
            GPU_WIDTH_MULT if str(device).startswith("cuda") else CPU_WIDTH_MULT)
        choices = {
            "device": device, "input_size": [in_h, in_w], "height": height, "width": width,
            "width_mult": width_mult, "crops": "three" if crops else "none",
            "every": settings.every if settings.every is not None else "auto",
            "intrinsics_known": known, "intrinsics_source": [c.source for c in cameras],
            "cameras": [dataclasses.asdict(c) for c in cameras], "learn_intrinsics": not known,
            "seed": settings.seed, "lr": settings.lr, "overrides": list(settings.overrides),
            "given_intrinsics": None if settings.intrinsics is None else list(settings.intrinsics),
            "given_hfov_deg": settings.hfov_deg,
        }
        _say(f"training on {device} at {height}x{width} (depth-network width {width_mult:g}), "
             f"{'three crops of each frame' if crops else 'whole frames'}; camera: "
             f"{'; '.join(sorted(set(choices['intrinsics_source'])))}"
             f"{' (learned in training)' if not known else ''}")
    prepare_settings = PrepareSettings(height=choices["height"], width=choices["width"], seq_length=3,
                                       seed=settings.seed, workers=settings.workers or default_workers())
    roots, motion, notes = [], {}, []
    for path, name, camera in zip(inputs, names, stored_cameras(choices)):
        root = out / DATA_DIR / name
        result = prepare_video(path, root, prepare_settings, camera, choices["every"], None, choices["crops"])
        roots.append(str(root.resolve()))
        for stream, report in result.manifest.get("every_auto", {}).items():
            motion[f"{name}/{stream}"] = report
        notes += result.manifest.get("notes", [])
        counts = result.manifest["counts"]
        strides = sorted({r["every"] for r in result.manifest.get("every_auto", {}).values()}) or [choices["every"]]
        _say(f"{path}: {counts['examples']} examples at stride {', '.join(map(str, strides))}")
    if earlier is None:
        recipe, why = (settings.recipe, "--recipe") if settings.recipe else choose_recipe(motion)
        choices["recipe"], choices["recipe_reason"] = recipe, why
        _say(f"recipe: {recipe} ({why})")
    strides = {name: sorted({r["every"] for key, r in motion.items() if key.split("/")[0] == name})
               for name in names}
    choices["strides"] = {name: (s[0] if s else (choices["every"] if choices["every"] != "auto" else 1))
                          for name, s in strides.items()}
    return {"choices": choices, "data_roots": roots, "motion": motion, "prepare_notes": notes}


def stored_cameras(choices: dict) -> list:
    """The `CameraSpec` of each input, as ``fit.json`` stores them (so `--resume` prepares the same data)."""
    from vid2depth.data.prepare import CameraSpec

    return [CameraSpec(**{**c, "K": None if c["K"] is None else tuple(c["K"])}) for c in choices["cameras"]]


def resumed_settings(settings: FitSettings, record: dict) -> FitSettings:
    """`settings` with what shaped the data and the training taken from the earlier fit: the seed,
    the learning rate, the `--set` items and the camera given (`--intrinsics`, `--hfov`), so that
    a resumed fit writes the same intrinsics.txt; a resumed run refuses any other config."""
    choices = record["choices"]
    camera = {}
    if "given_intrinsics" in choices:  # a fit.json of before these keys keeps this invocation's flags
        given = choices["given_intrinsics"]
        camera = {"intrinsics": None if given is None else tuple(given), "hfov_deg": choices["given_hfov_deg"]}
    return dataclasses.replace(settings, seed=choices["seed"], lr=choices["lr"], overrides=tuple(choices["overrides"]),
                               **camera)


def fit_config(settings: FitSettings, record: dict) -> Config:
    """The training config of a fit: the demo's CPU-tested base (lr, mean-normalised smoothness),
    the chosen frame size and width, the recipe, learned intrinsics when the camera is unknown (and then
    the vehicle recipe without its mount: `vid2depth.config.vehicle_recipe`), the budget, then `--set`."""
    choices = record["choices"]
    budget = settings.budget_s
    if budget is None and settings.steps is None:
        budget = DEFAULT_BUDGET_S
    config = Config(
        data=DataConfig(roots=tuple(record["data_roots"]), height=choices["height"], width=choices["width"],
                        num_workers=1),
        model=ModelConfig(width=choices["width_mult"], learn_intrinsics=choices["learn_intrinsics"]),
        # Mean-normalised smoothness: with the release's raw disparity, short runs lower the term by
        # pushing every disparity down at once and settle on a near-constant depth (the demo's).
        loss=LossConfig(normalize_smoothness=True),
        train=TrainConfig(lr=settings.lr, time_budget_s=budget, max_steps=settings.steps, epochs=1000,
                          seed=settings.seed, device=choices["device"], precision=settings.precision,
                          init_from="" if settings.init_from is None else str(Path(settings.init_from).resolve()),
                          log_every=5, image_log_every=200, checkpoint_every=100),
    )
    recipe = RECIPES[choices["recipe"]]
    if choices["recipe"] == "vehicle":
        recipe = vehicle_recipe(choices["learn_intrinsics"])
    return config.with_overrides([*recipe, *settings.overrides])


def _train(settings: FitSettings, record: dict, out: Path) -> dict:
    """Stage 2: train (or, with `--resume`, go on training) in OUT/run."""
    from vid2depth.training.trainer import train

    config = fit_config(settings, record)
    run_dir = out / RUN_DIR
    resume = settings.resume and (run_dir / "checkpoints" / "last.pt").is_file()
    if not resume and run_dir.exists():
        shutil.rmtree(run_dir)  # a run killed before its first checkpoint: nothing to keep
    result = train(config, run_dir, resume=resume)
    if result.stop_reason == "sigterm":
        raise KeyboardInterrupt(f"SIGTERM at step {result.step}; continue with --resume")
    training = {"steps": result.step, "stop_reason": result.stop_reason, "last": str(result.last_checkpoint),
                "best": str(result.best_checkpoint) if result.best_checkpoint else None,
                "best_metric": result.best_metric, "best_value": result.best_value,
                "val": result.val_metrics, "collapse_warning": result.collapse_warning,
                "budget_s": config.train.time_budget_s, "max_steps": config.train.max_steps}
    _say(f"trained {result.step} steps ({result.stop_reason})")
    if result.collapse_warning:
        _say(result.collapse_warning)
    return training


def chosen_checkpoint(training: dict) -> Path:
    """`best.pt` (lowest validation photometric error), else `last.pt`."""
    best = training.get("best")
    return Path(best) if best and Path(best).is_file() else Path(training["last"])


def _infer(settings: FitSettings, record: dict, names: list[str], out: Path) -> dict:
    """Stage 3: depth for every frame, the trajectory at the training stride, the fused cloud."""
    from vid2depth.eval.infer import checkpoint_intrinsics, infer_to_files, model_device
    from vid2depth.models.pose_net import mount_angles_deg
    from vid2depth.precision import for_inference
    from vid2depth.training.checkpoint import load_checkpoint, models_from_state

    checkpoint = chosen_checkpoint(record["training"])
    state = load_checkpoint(checkpoint)
    depth_net, pose_net, config = models_from_state(state, checkpoint, record["choices"]["device"])
    outputs = {"checkpoint": str(checkpoint)}
    if getattr(pose_net, "mount", None) is not None:
        right, down = mount_angles_deg(pose_net.mount)
        outputs["mount_deg"] = {"right": right, "down": down}
        _say(f"learned mount: on a straight road the camera travels {right:+.1f} deg to the right and {down:+.1f} "
             "deg down of its optical axis (beside each snippet's own pitch)")
    device = model_device(depth_net)
    depth_net, pose_net, _ = for_inference(depth_net, pose_net, settings.precision, device)
    known = checkpoint_intrinsics(state)
    train_K = None if known is None else known[0]
    intrinsics = _full_frame_intrinsics(settings, record, train_K)
    if intrinsics is not None:
        outputs["intrinsics"] = intrinsics
        fx, fy, cx, cy = intrinsics["fx_fy_cx_cy"]
        text = (f"# {intrinsics['source']}; {intrinsics['size'][1]}x{intrinsics['size'][0]} frames\n"
                f"{fx:.6g} 0 {cx:.6g}\n0 {fy:.6g} {cy:.6g}\n0 0 1\n")
        (out / "intrinsics.txt").write_text(text)
    per_input = {}
    for path, name in zip(record["inputs"], names):
        stride = int(record["choices"]["strides"][name])
        given = intrinsics["fx_fy_cx_cy"] if intrinsics is not None and intrinsics["size"] == _size_of(path) else None
        summary = infer_to_files(
            depth_net, pose_net, config.model.num_frames, config.data.height, config.data.width, path, out / name,
            intrinsics=given, train_intrinsics=train_K, overwrite=True, shape=settings.shape, pose_every=stride,
            fused_cloud_every=settings.cloud_every, progress=settings.progress,
        )
        per_input[name] = summary
    outputs["inputs"] = per_input
    return outputs


def _size_of(path: str | Path) -> list[int]:
    image, _ = first_frame(Path(path))
    return list(image.shape[:2])


def _full_frame_intrinsics(settings: FitSettings, record: dict, train_K: np.ndarray | None) -> dict | None:
    """The camera of the (first) input's full-size frames: the given one, else the learned one
    scaled from the training frames (whole frames only: a learned camera is never trained on crops)."""
    choices = record["choices"]
    in_h, in_w = choices["input_size"]
    if settings.intrinsics is not None:
        return {"fx_fy_cx_cy": list(settings.intrinsics), "size": [in_h, in_w], "source": "--intrinsics"}
    if settings.hfov_deg is not None:
        from vid2depth.data.prepare import intrinsics_from_hfov_np

        K = intrinsics_from_hfov_np(in_w, in_h, settings.hfov_deg)
        return {"fx_fy_cx_cy": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], "size": [in_h, in_w],
                "source": f"--hfov {settings.hfov_deg:g}"}
    if train_K is None or choices["crops"] != "none":
        return None
    sx, sy = in_w / choices["width"], in_h / choices["height"]
    # Pixel centres: u_full + 0.5 = (u_train + 0.5) * s (docs/conventions.md).
    fx, fy = train_K[0, 0] * sx, train_K[1, 1] * sy
    cx, cy = (train_K[0, 2] + 0.5) * sx - 0.5, (train_K[1, 2] + 0.5) * sy - 0.5
    source = "learned in training" if choices["learn_intrinsics"] else "; ".join(sorted(set(choices["intrinsics_source"])))
    return {"fx_fy_cx_cy": [float(fx), float(fy), float(cx), float(cy)], "size": [in_h, in_w], "source": source,
            "hfov_deg": float(np.degrees(2 * np.arctan(in_w / (2 * fx))))}


# --- the report ----------------------------------------------------------------------------------


def write_report(out: Path, record: dict) -> Path:
    """``report.html`` (pictures in ``report/``): the choices, the training curve, depth of a few
    frames of each input, its trajectory and a view of its fused cloud, and every warning."""
    import matplotlib

    matplotlib.use("Agg")
    from vid2depth.demo.report import plot_training_curves

    pictures = out / "report"
    pictures.mkdir(exist_ok=True)
    images: list[tuple[str, str]] = []
    plot_training_curves(out / RUN_DIR, pictures / "training.png")
    images.append(("Training curve", "report/training.png"))
    for name, summary in record.get("outputs", {}).get("inputs", {}).items():
        strip = _depth_strip(out / name, pictures / f"{name}_depth.png")
        if strip is not None:
            images.append((f"{name}: frames and depth (near is bright)", f"report/{name}_depth.png"))
        if (out / name / "trajectory.png").is_file():
            shutil.copyfile(out / name / "trajectory.png", pictures / f"{name}_trajectory.png")
            images.append((f"{name}: camera trajectory (up to scale)", f"report/{name}_trajectory.png"))
        cloud = summary.get("outputs", {}).get("fused_cloud")
        if cloud and _cloud_view(Path(cloud), pictures / f"{name}_cloud.png") is not None:
            images.append((f"{name}: fused point cloud, seen from above (up to scale)", f"report/{name}_cloud.png"))
    choices, training = record["choices"], record.get("training", {})
    rows = [
        ("inputs", ", ".join(record["inputs"])),
        ("recipe", f"{choices['recipe']}: {choices['recipe_reason']}"),
        ("frame stride", ", ".join(f"{k}: {v}" for k, v in choices["strides"].items())),
        ("training frames", f"{choices['height']}x{choices['width']}, "
                            f"{'three crops per frame' if choices['crops'] == 'three' else 'whole frames'}"),
        ("camera", "; ".join(sorted(set(choices["intrinsics_source"]))) +
                   (" (learned in training)" if choices["learn_intrinsics"] else "")),
        ("device", f"{choices['device']}, depth-network width {choices['width_mult']:g}"),
        ("training", f"{training.get('steps')} steps ({training.get('stop_reason')})"),
        ("checkpoint", record.get("outputs", {}).get("checkpoint", "")),
        ("time", ", ".join(f"{k} {v:.0f} s" for k, v in record.get("timings_s", {}).items())),
    ]
    intrinsics = record.get("outputs", {}).get("intrinsics")
    if intrinsics:
        fx, fy, cx, cy = intrinsics["fx_fy_cx_cy"]
        rows.append(("intrinsics", f"fx {fx:.1f}, fy {fy:.1f}, cx {cx:.1f}, cy {cy:.1f} at "
                                   f"{intrinsics['size'][1]}x{intrinsics['size'][0]} ({intrinsics['source']})"))
    warnings = list(record.get("warnings", [])) + list(record.get("prepare_notes", []))
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>vid2depth fit</title>",
        "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
        "img{max-width:100%;border:1px solid #ddd}.warn{background:#fff3cd;padding:.5em;border:1px solid #e0c36b}"
        "</style></head><body><h1>vid2depth fit</h1>",
        "<p>Depth and camera motion learned from the video itself, without ground truth. Depth, the trajectory "
        "and the point cloud share one unknown monocular scale.</p>",
    ]
    for warning in warnings:
        parts.append(f"<p class='warn'>{html.escape(warning)}</p>")
    parts.append("<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                                     for k, v in rows) + "</table>")
    for heading, relative in images:
        parts.append(f"<h2>{html.escape(heading)}</h2><img src='{html.escape(relative)}' alt='{html.escape(heading)}'>")
    parts.append("</body></html>")
    path = out / "report.html"
    path.write_text("\n".join(parts))
    return path


def _depth_strip(folder: Path, path: Path, count: int = 4) -> Path | None:
    """Four frames evenly through a video, each input above its colour-mapped depth."""
    from PIL import Image

    pngs = sorted((folder / "depth").glob("frame_*.png"))
    if not pngs:
        return None
    picks = [pngs[i] for i in np.unique(np.linspace(0, len(pngs) - 1, count).round().astype(int))]
    summary = json.loads((folder / "summary.json").read_text())
    from vid2depth.eval.infer import load_frames, resize_frames

    frames, _, _ = load_frames(summary["input"])
    h, w = summary.get("output_size", summary["model_size"])
    columns = []
    for png in picks:
        index = int(png.stem.split("_")[1])
        image = resize_frames([frames[index]], h, w)[0]
        depth = np.asarray(Image.open(png).convert("RGB"))
        columns.append(np.concatenate([image, depth], axis=0))
    Image.fromarray(np.concatenate(columns, axis=1)).save(path)
    return path


def _cloud_view(ply: Path, path: Path, max_points: int = 40000) -> Path | None:
    """A top view (x right, z forward) of a PLY cloud, coloured by its own colours."""
    import matplotlib.pyplot as plt

    from vid2depth.eval.visualize import read_ply

    points, colours = read_ply(ply)
    if len(points) == 0:
        return None
    step = max(1, len(points) // max_points)
    points = points[::step]
    colours = None if colours is None else colours[::step]
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.scatter(points[:, 0], points[:, 2], s=0.5, c=None if colours is None else colours / 255.0)
    ax.set_xlabel("x (right)")
    ax.set_ylabel("z (forward)")
    ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- scoring against ground truth (synthetic worlds, benchmarks) ---------------------------------


def score_depth(depth_dir: Path, truth: Sequence[np.ndarray], max_depth: float = 80.0) -> dict:
    """A fit's (or `infer`'s) depth maps ``depth_dir/frame_*.npy`` against ground truth of the
    same frames, in order: Abs Rel and δ<1.25, median-scaled per frame (monocular depth has no
    scale), at the truth's size (`evaluate_depth_arrays` resizes the predictions), no crop, capped
    at `max_depth`; and the same for a constant map, the score of a network that learned nothing."""
    from vid2depth.eval.depth import evaluate_depth_arrays

    paths = sorted(Path(depth_dir).glob("frame_*.npy"))
    if len(paths) != len(truth):
        raise ValueError(f"{depth_dir}: {len(paths)} depth maps for {len(truth)} ground-truth frames")
    predictions = [np.load(p) for p in paths]
    cap = f"{max_depth:g}"
    learned = evaluate_depth_arrays(truth, predictions, caps=(max_depth,), crop=None)["caps"][cap]
    constant = evaluate_depth_arrays(truth, [np.ones_like(p) for p in predictions], caps=(max_depth,),
                                     crop=None)["caps"][cap]
    return {"abs_rel": learned["abs_rel"], "a1": learned["a1"], "constant_abs_rel": constant["abs_rel"],
            "constant_a1": constant["a1"], "frames": len(paths)}
