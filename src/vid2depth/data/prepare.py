"""Shared machinery of `vid2depth prepare`: from streams of frames to training examples on disk.

A source (KITTI raw, KITTI odometry, Cityscapes, video files and image folders; one module each)
turns its input into `Stream`s: one monocular camera each, with its frames in order and its
intrinsics. For every stream, a worker reads the frames, crops and resizes them (`View`,
`fit_frame`, `fit_intrinsics`), optionally drops static frames by frame difference, and writes
every run of `seq_length` consecutive kept frames as one example through `vid2depth.data.format`
(the release's layout). Streams run in parallel in a process pool; examples that are already
complete on disk are not written again; `train.txt`, `val.txt` and `manifest.json` (counts,
settings, every skipped input with its reason) are written at the end.

Resizing is PIL's: a box reduction by the integer part of the shrink factor, then its bilinear
filter, which widens its support by the remaining factor (`reducing_gap=1`); every output pixel
averages its whole footprint (antialiased, no point-sampling), at half the cost of one bilinear
pass over the full frame. Both steps map output pixel centres to input ones as
`u_in = (u_out + 0.5) / s - 0.5`, the exact rule of docs/conventions.md that
`scale_intrinsics_np` applies to the intrinsics (pinned by a ramp test).
"""

from __future__ import annotations

import multiprocessing
import shutil
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Protocol

import numpy as np
from PIL import Image
from tqdm import tqdm

from vid2depth.choices import default_workers
from vid2depth.data.format import (
    ExampleRef,
    example_is_complete,
    parse_intrinsics,
    read_manifest,
    write_example,
    write_manifest,
    write_split,
)
from vid2depth.fileio import remove_stale_temporaries

CROP_MODES: tuple[str, ...] = ("none", "three")
RESIZE_REDUCING_GAP = 1.0
"""PIL's `reducing_gap`: box-reduce by the integer part of the factor before the bilinear pass."""
THREE_CROP_NAMES: tuple[str, ...] = ("upper", "middle", "lower")


@dataclass(frozen=True)
class PrepareSettings:
    """Settings shared by every source."""

    height: int = 128
    """Output frame height in pixels (the release's 128)."""
    width: int = 416
    """Output frame width in pixels (the release's 416)."""
    seq_length: int = 3
    """Frames per example, side by side in one image."""
    val_fraction: float = 0.1
    """Share of the examples listed in val.txt (a seeded random choice)."""
    seed: int = 0
    """Seed of the train/val choice."""
    workers: int = field(default_factory=default_workers)
    """Processes that prepare streams in parallel; 1 runs everything in this process."""
    overwrite: bool = False
    """Write into a folder that holds other data or data prepared with other settings, rewriting
    every example (files of the old data that the new one does not name are left alone)."""

    def __post_init__(self) -> None:
        if self.height < 4 or self.width < 4:
            raise ValueError(f"output size must be at least 4x4, got {self.height}x{self.width}")
        if self.seq_length < 2:
            raise ValueError(f"seq_length must be >= 2, got {self.seq_length}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")

    def recorded(self) -> dict:
        """The settings as manifest.json records them (`overwrite` is how, not what, to write)."""
        return {k: v for k, v in asdict(self).items() if k != "overwrite"}


RUN_ONLY_SETTINGS: tuple[str, ...] = ("workers",)
"""Recorded settings that do not change the examples, so a re-run may change them."""
PROGRESS_INTERVAL_S = 5.0
"""Seconds between progress lines when the progress goes to a log rather than a terminal."""


# ---------------------------------------------------------------------------------------------
# Intrinsics (numpy twins of vid2depth.geometry.camera, same exact pixel-centre rule)


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def check_intrinsics(K: np.ndarray, height: int, width: int, source: str) -> np.ndarray:
    """Return `K` as float64 3x3 if it is a possible pinhole camera for a `height x width` image.

    Raises:
        ValueError: naming `source` and the impossible value (non-finite, focal length <= 0,
            principal point outside the image, last row not `[0, 0, 1]`).
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{source}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{source}: intrinsics contain a non-finite value: {K.tolist()}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise ValueError(f"{source}: focal lengths must be > 0, got fx={fx}, fy={fy}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"{source}: intrinsics must be upper-triangular with last row [0, 0, 1], got {K.tolist()}")
    if not (0 <= cx <= width - 1 and 0 <= cy <= height - 1):
        raise ValueError(
            f"{source}: principal point ({cx}, {cy}) lies outside the {width}x{height} image"
        )
    return K


def intrinsics_from_hfov_np(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """`fx = fy = (W / 2) / tan(hfov / 2)`, principal point at the image centre `((W-1)/2, (H-1)/2)`."""
    if not 0 < hfov_deg < 180:
        raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {hfov_deg}")
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    return make_K(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def scale_intrinsics_np(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """After a resize by `(sx, sy)`: `fx' = sx fx`, `cx' = sx (cx + 0.5) - 0.5` (and likewise y)."""
    out = np.array(K, dtype=np.float64)
    out[0, 0] = K[0, 0] * sx
    out[0, 1] = K[0, 1] * sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] = K[1, 1] * sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def crop_intrinsics_np(K: np.ndarray, left: float, top: float) -> np.ndarray:
    """After removing `left` columns and `top` rows: `cx' = cx - left`, `cy' = cy - top`."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def read_cam_file(path: Path) -> np.ndarray:
    """A 3x3 intrinsics file: 9 numbers, comma- and/or whitespace-separated (the release's `_cam.txt`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: camera intrinsics file is missing")
    return parse_intrinsics(path.read_text(), str(path))


@dataclass(frozen=True)
class CameraSpec:
    """How a stream gets the intrinsics of its original (uncropped, full-size) frames.

    Exactly one of `K` (a fixed matrix), `hfov_deg` (a guessed field of view) or `exif`
    (the focal length stored in the first image) is used, in that order.
    """

    K: tuple[float, ...] | None = None
    """The 9 numbers of a fixed 3x3 matrix, row-major."""
    hfov_deg: float | None = None
    """Horizontal field of view in degrees; principal point at the image centre."""
    exif: bool = False
    """Read the focal length from the first image's EXIF data."""
    source: str = ""
    """Where the intrinsics came from, for messages and the manifest."""
    known: bool = True
    """False when nobody knows the camera (`--unknown-intrinsics`): `hfov_deg` is then a nominal
    guess, and the manifest says so, so that `train` learns the intrinsics instead."""

    @staticmethod
    def fixed(K: np.ndarray, source: str) -> CameraSpec:
        return CameraSpec(K=tuple(float(x) for x in np.asarray(K, dtype=np.float64).reshape(-1)), source=source)

    def resolve(self, height: int, width: int, first_input: str) -> np.ndarray:
        """The intrinsics of a `height x width` original frame, validated."""
        if self.K is not None:
            K = np.array(self.K, dtype=np.float64).reshape(3, 3)
            where = self.source or "intrinsics"
        elif self.hfov_deg is not None:
            K = intrinsics_from_hfov_np(width, height, self.hfov_deg)
            where = f"--hfov {self.hfov_deg}"
        elif self.exif:
            K = exif_intrinsics(Path(first_input), height, width)
            where = f"{first_input} (EXIF focal length)"
        else:
            raise ValueError(f"{first_input}: no intrinsics given; use --hfov, --cam or --intrinsics")
        return check_intrinsics(K, height, width, where)


# EXIF tags (CIPA DC-008, Exif 2.3): FocalLengthIn35mmFilm is the focal length of the lens
# that gives the same angle of view on a 36x24 mm frame, matched on the diagonal.
_EXIF_IFD = 0x8769
_FOCAL_LENGTH_35MM = 0xA405
_FULL_FRAME_DIAGONAL_MM = float(np.hypot(36.0, 24.0))


def exif_intrinsics(path: Path, height: int, width: int) -> np.ndarray:
    """Intrinsics from the EXIF 35 mm-equivalent focal length: `f = f35 * diag_px / 43.27 mm`.

    Raises:
        ValueError: the file has no usable `FocalLengthIn35mmFilm` entry.
    """
    try:
        with Image.open(path) as image:
            exif = image.getexif()
            f35 = exif.get_ifd(_EXIF_IFD).get(_FOCAL_LENGTH_35MM) or exif.get(_FOCAL_LENGTH_35MM)
    except Exception as error:  # PIL raises many types for unreadable files
        raise ValueError(f"{path}: cannot read EXIF data ({error})") from None
    if not f35 or float(f35) <= 0:
        raise ValueError(
            f"{path}: no EXIF FocalLengthIn35mmFilm entry; give the intrinsics with --hfov, --cam or --intrinsics"
        )
    f = float(f35) * float(np.hypot(width, height)) / _FULL_FRAME_DIAGONAL_MM
    return make_K(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


# ---------------------------------------------------------------------------------------------
# Crops and resizing


@dataclass(frozen=True)
class View:
    """One crop of the original frame, resized to the output size; `suffix` names its folder."""

    suffix: str
    top: int
    left: int
    height: int
    width: int


def make_views(image_height: int, image_width: int, out_height: int, out_width: int,
               crops: str = "none", crop_bottom: float = 0.0) -> list[View]:
    """The views of a frame: the whole frame, or the release's three vertical crops.

    `crop_bottom` removes that fraction of the rows at the bottom first (Cityscapes' car hood).
    With `crops="three"`, a frame taller than the output aspect gives three full-width crops of
    the output aspect (upper, middle, lower, suffixes `_upper`, ...); a frame that is not
    taller gives the whole frame only.
    """
    if crops not in CROP_MODES:
        raise ValueError(f"crops must be one of {CROP_MODES}, got {crops!r}")
    if not 0 <= crop_bottom < 1:
        raise ValueError(f"crop_bottom must be in [0, 1), got {crop_bottom}")
    usable = image_height - int(round(image_height * crop_bottom))
    whole = [View("", 0, 0, usable, image_width)]
    if crops == "none":
        return whole
    crop_height = int(round(image_width * out_height / out_width))
    if crop_height >= usable:
        return whole
    tops = (0, (usable - crop_height) // 2, usable - crop_height)
    return [View(f"_{name}", top, 0, crop_height, image_width) for name, top in zip(THREE_CROP_NAMES, tops)]


def fit_frame(image: np.ndarray, view: View, out_height: int, out_width: int) -> np.ndarray:
    """Crop `image` `(H, W, 3)` uint8 to `view` and resize it (box-reduce, then bilinear; antialiased)."""
    crop = image[view.top : view.top + view.height, view.left : view.left + view.width]
    if crop.shape[:2] == (out_height, out_width):
        return np.ascontiguousarray(crop)
    resized = Image.fromarray(crop).resize(
        (out_width, out_height), Image.Resampling.BILINEAR, reducing_gap=RESIZE_REDUCING_GAP
    )
    return np.asarray(resized)


def fit_sparse_depth(depth: np.ndarray, view: View, out_height: int, out_width: int) -> np.ndarray:
    """A sparse depth map `(H, W)` (0 = no point) through `fit_frame`'s crop and resize: each
    point goes to the output pixel that contains its pixel centre, the nearest point winning
    where several land on one pixel. Returns `(out_height, out_width)` float32, 0 = no point.

    The output pixel of input pixel `u` is `floor((u - left + 0.5) * out_w / w)`, the same
    pixel-centre rule as `fit_intrinsics`, so the depth lines up with the fitted intrinsics.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    crop = depth[view.top : view.top + view.height, view.left : view.left + view.width]
    v, u = np.nonzero(crop > 0)
    u_out = np.floor((u + 0.5) * out_width / view.width).astype(np.int64)
    v_out = np.floor((v + 0.5) * out_height / view.height).astype(np.int64)
    out = np.full(out_height * out_width, np.inf)
    np.minimum.at(out, v_out * out_width + u_out, crop[v, u].astype(np.float64))
    out[~np.isfinite(out)] = 0
    return out.reshape(out_height, out_width).astype(np.float32)


def fit_intrinsics(K: np.ndarray, view: View, out_height: int, out_width: int) -> np.ndarray:
    """Intrinsics of `fit_frame`'s output: crop, then resize by `(out_w / w, out_h / h)`."""
    cropped = crop_intrinsics_np(K, view.left, view.top)
    return scale_intrinsics_np(cropped, out_width / view.width, out_height / view.height)


def mean_abs_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two uint8 images, in [0, 1]."""
    return float(np.mean(np.abs(a.astype(np.int16) - b.astype(np.int16)))) / 255.0


# ---------------------------------------------------------------------------------------------
# Frames and streams


@dataclass
class FrameItem:
    """One frame of a stream, or the reason it could not be read."""

    frame_id: str
    input: str
    image: np.ndarray | None = None
    error: str | None = None


class FrameSource(Protocol):
    def iterate(self) -> Iterator[FrameItem]: ...

    @property
    def decoded(self) -> int: ...

    @property
    def estimated_frames(self) -> int | None: ...


def load_image(path: Path) -> np.ndarray:
    """Read an image file as `(H, W, 3)` uint8 RGB; raises ValueError naming the file."""
    try:
        with Image.open(path) as image:
            image.load()
            return np.asarray(image.convert("RGB"))
    except Exception as error:  # PIL raises many types for truncated or corrupt files
        raise ValueError(f"{path}: cannot read image ({error})") from None


@dataclass
class FileFrames:
    """Frames stored as image files, already in order and sub-sampled."""

    paths: list[Path]
    frame_ids: list[str]
    _decoded: int = 0

    def iterate(self) -> Iterator[FrameItem]:
        for path, frame_id in zip(self.paths, self.frame_ids):
            try:
                image = load_image(path)
            except ValueError as error:
                yield FrameItem(frame_id, str(path), error=str(error))
                continue
            self._decoded += 1
            yield FrameItem(frame_id, str(path), image=image)

    @property
    def decoded(self) -> int:
        return self._decoded

    @property
    def estimated_frames(self) -> int | None:
        return len(self.paths)


@dataclass
class Stream:
    """One monocular camera: its frames in order, how to get its intrinsics, and its crops."""

    folder: str
    """Output folder name (views append their suffix)."""
    input: str
    """The input it comes from (a drive, a video file, ...), for messages."""
    frames: FrameSource
    camera: CameraSpec
    crops: str = "none"
    crop_bottom: float = 0.0
    static_threshold: float = 0.0
    """Drop a frame whose mean absolute difference to the last kept frame is below this (0: off)."""


@dataclass
class StreamReport:
    folder: str
    frames_decoded: int = 0
    frames_read: int = 0
    frames_kept: int = 0
    static_removed: int = 0
    written: int = 0
    existing: int = 0
    refs: list[ExampleRef] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    intrinsics: dict[str, list[float]] = field(default_factory=dict)


@dataclass(frozen=True)
class _Layout:
    """What the first readable frame fixes for its whole stream."""

    size: tuple[int, ...]
    views: list[View]
    Ks: list[np.ndarray]


def _layout(stream: Stream, item: FrameItem, settings: PrepareSettings) -> _Layout:
    height, width = item.image.shape[:2]
    views = make_views(height, width, settings.height, settings.width, stream.crops, stream.crop_bottom)
    K = stream.camera.resolve(height, width, item.input)
    return _Layout(item.image.shape, views, [fit_intrinsics(K, v, settings.height, settings.width) for v in views])


def _fit_views(image: np.ndarray, views: list[View], height: int, width: int) -> list[np.ndarray]:
    return [fit_frame(image, view, height, width) for view in views]


def _fitted_frames(stream: Stream, settings: PrepareSettings, pool: ThreadPoolExecutor, depth: int,
                   layout: list[_Layout]) -> Iterator[tuple[FrameItem, Future | None]]:
    """The stream's frames in order, each with the future of its fitted views (None: unusable).

    Fitting runs `depth` frames ahead in `pool` (PIL releases the GIL while resizing), so the
    decoder, the resizer and the writer overlap. `layout` receives the stream's `_Layout`.
    """
    pending: deque[tuple[FrameItem, Future | None]] = deque()
    for item in stream.frames.iterate():
        future = None
        if item.image is not None:
            if not layout:
                layout.append(_layout(stream, item, settings))
            size = layout[0].size
            if item.image.shape != size:
                item = FrameItem(item.frame_id, item.input, error=(
                    f"frame size {item.image.shape[1]}x{item.image.shape[0]} differs from the stream's "
                    f"{size[1]}x{size[0]}"))
            else:
                future = pool.submit(_fit_views, item.image, layout[0].views, settings.height, settings.width)
                item = FrameItem(item.frame_id, item.input)
        pending.append((item, future))
        if len(pending) > depth:
            yield pending.popleft()
    yield from pending


def run_stream(stream: Stream, root: Path, settings: PrepareSettings,
               on_frame: Callable[[], None] | None = None, threads: int = 1,
               rewrite: bool = False) -> StreamReport:
    """Read, fit and write one stream, fitting and writing in `threads` threads.

    Examples already complete on disk are kept, unless `rewrite` (they belong to other data).
    """
    root = Path(root)
    report = StreamReport(stream.folder)
    L = settings.seq_length
    layout: list[_Layout] = []
    windows: list[deque] = []
    last_kept: np.ndarray | None = None
    depth = 2 * threads
    writes: deque[Future] = deque()
    with ThreadPoolExecutor(max_workers=threads) as pool:
        for item, future in _fitted_frames(stream, settings, pool, depth, layout):
            if on_frame is not None:
                on_frame()
            if not windows and layout:
                windows = [deque(maxlen=L) for _ in layout[0].views]
                report.intrinsics = {stream.folder + v.suffix: k.reshape(-1).tolist()
                                     for v, k in zip(layout[0].views, layout[0].Ks)}
            if future is None:
                report.skipped.append({"input": item.input, "reason": item.error})
                # An example must be consecutive frames, so none may span the unusable one.
                for window in windows:
                    window.clear()
                continue
            fitted = future.result()
            report.frames_read += 1
            if (stream.static_threshold > 0 and last_kept is not None
                    and mean_abs_difference(fitted[0], last_kept) < stream.static_threshold):
                report.static_removed += 1
                continue
            last_kept = fitted[0]
            report.frames_kept += 1
            for view, K_view, window, frame in zip(layout[0].views, layout[0].Ks, windows, fitted):
                window.append((item.frame_id, frame))
                if len(window) < L:
                    continue
                ref = ExampleRef(stream.folder + view.suffix, window[L // 2][0])
                if not rewrite and example_is_complete(root, ref):
                    report.existing += 1
                else:
                    writes.append(pool.submit(write_example, root, ref, [f for _, f in window], K_view))
                    report.written += 1
                report.refs.append(ref)
            while len(writes) > depth:
                writes.popleft().result()
        for write in writes:
            write.result()
    report.frames_decoded = stream.frames.decoded
    if not report.refs and not report.skipped:
        report.skipped.append({"input": stream.input, "reason": _too_short(report, L)})
    return report


def _too_short(report: StreamReport, seq_length: int) -> str:
    if report.frames_read == 0:
        return "no frames could be read"
    static = f", {report.static_removed} dropped as static" if report.static_removed else ""
    return (f"only {report.frames_kept} frame(s) kept of {report.frames_read} read{static}: "
            f"fewer than one {seq_length}-frame example")


# ---------------------------------------------------------------------------------------------
# Splits, the manifest and the parallel driver


def split_refs(refs: Sequence[ExampleRef], val_fraction: float, seed: int) -> tuple[list[ExampleRef], list[ExampleRef]]:
    """A seeded random `val_fraction` of the examples for validation (at least one when possible).

    The choice depends only on the set of examples and the seed, so re-running gives the same lists.
    """
    ordered = sorted(set(refs), key=lambda r: (r.folder, r.frame_id))
    n = len(ordered)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    chosen = set(np.random.default_rng(seed).permutation(n)[:n_val].tolist())
    train = [r for i, r in enumerate(ordered) if i not in chosen]
    val = [r for i, r in enumerate(ordered) if i in chosen]
    return train, val


@dataclass
class PrepareResult:
    root: Path
    train: int
    val: int
    written: int
    existing: int
    manifest: dict


def prepare_streams(
    streams: Sequence[Stream],
    root: Path,
    settings: PrepareSettings,
    source: str,
    input_path: Path,
    source_settings: dict | None = None,
    skipped: Sequence[dict] = (),
    counts: dict | None = None,
    extra: dict | None = None,
) -> PrepareResult:
    """Prepare every stream (in parallel), then write the splits and the manifest.

    Args:
        skipped: inputs the source already left out, `{"input", "reason"}` each.
        counts: source-specific counts for the manifest (excluded test scenes, ...).
        extra: further source-specific manifest entries.
    A folder that holds anything but an earlier run of this command with the same settings is
    refused unless `settings.overwrite`; an earlier run's examples are kept (a re-run finishes
    an interrupted one) and the temporary files of a killed one are removed. SIGTERM stops the
    work like Ctrl-C (KeyboardInterrupt), worker processes included.

    Raises:
        ValueError: the output folder holds other data, or no example could be made (the
            message gives the first skip reasons; the folder is then removed if this call made it).
    """
    root = Path(root)
    recorded = {**settings.recorded(), **(source_settings or {})}
    rewrite = _claim_output(root, settings.overwrite, source, input_path, recorded)
    created = not root.exists()
    if not created:
        remove_stale_temporaries(root)
    write_manifest(root, {"source": source, "input": str(input_path), "settings": recorded, "complete": False})
    with _signals_interrupt():
        reports = _run_all(list(streams), root, settings, rewrite)
    reports.sort(key=lambda r: r.folder)
    all_skipped = list(skipped) + [s for r in reports for s in r.skipped]
    refs = [ref for r in reports for ref in r.refs]
    if not refs:
        if created:
            shutil.rmtree(root, ignore_errors=True)
        reasons = "; ".join(f"{s['input']}: {s['reason']}" for s in all_skipped[:5])
        detail = f" ({reasons})" if reasons else ""
        raise ValueError(
            f"{input_path}: no {settings.seq_length}-frame example could be made from "
            f"{len(streams)} stream(s){detail}"
        )
    train, val = split_refs(refs, settings.val_fraction, settings.seed)
    write_split(root, "train", train)
    write_split(root, "val", val)
    manifest = {
        "source": source,
        "input": str(input_path),
        "settings": recorded,
        "complete": True,
        "counts": {
            "streams": len(reports),
            "frames_decoded": sum(r.frames_decoded for r in reports),
            "frames_read": sum(r.frames_read for r in reports),
            "frames_kept": sum(r.frames_kept for r in reports),
            "static_frames_removed_by_difference": sum(r.static_removed for r in reports),
            "examples": len(refs),
            "examples_written": sum(r.written for r in reports),
            "examples_already_complete": sum(r.existing for r in reports),
            "train": len(train),
            "val": len(val),
            "skipped_inputs": len(all_skipped),
            **(counts or {}),
        },
        "streams": {
            r.folder: {"frames_kept": r.frames_kept, "examples": len(r.refs), "intrinsics": r.intrinsics}
            for r in reports
        },
        "skipped": all_skipped,
        **(extra or {}),
    }
    write_manifest(root, manifest)
    return PrepareResult(root, len(train), len(val), manifest["counts"]["examples_written"],
                         manifest["counts"]["examples_already_complete"], manifest)


def _claim_output(root: Path, overwrite: bool, source: str, input_path: Path, recorded: dict) -> bool:
    """Check that `root` may receive this preparation; True when its examples must be rewritten.

    Raises:
        ValueError: `root` is non-empty and not an earlier run with these settings (not `overwrite`).
    """
    if not root.is_dir() or not any(root.iterdir()):
        return False
    try:
        previous = read_manifest(root)
    except ValueError:  # an unreadable manifest.json is not ours to trust
        previous = None
    if previous is not None and previous.get("source") != source:
        reason = f"holds a {previous.get('source')!r} dataset, not {source!r}"
    elif previous is None or "settings" not in previous:
        reason = "holds files but no manifest.json of `vid2depth prepare`"
    elif Path(previous.get("input", "")).resolve() != Path(input_path).resolve():
        reason = f"was prepared from {previous.get('input')}, not {input_path}"
    else:
        old = previous["settings"]
        changed = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in recorded.items()
                   if k not in RUN_ONLY_SETTINGS and old.get(k) != v]
        if not changed:
            return False
        reason = f"was prepared with other settings ({', '.join(changed)}), so its examples would be mixed"
    if not overwrite:
        raise ValueError(f"{root}: {reason}; choose another --out or pass --overwrite")
    return True


@contextmanager
def _signals_interrupt() -> Iterator[None]:
    """Within: SIGTERM raises KeyboardInterrupt, as Ctrl-C does, so that the work stops cleanly."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"{signal.Signals(signum).name}; run the same command again to finish")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class _LogProgress:
    """tqdm's `update`/`close` for a log: a line every `PROGRESS_INTERVAL_S` seconds and at the end."""

    def __init__(self, total: int | None, desc: str, unit: str) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.count = 0
        self.started = self.printed = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.count += n
        if time.monotonic() - self.printed >= PROGRESS_INTERVAL_S:
            self._print()

    def _print(self) -> None:
        self.printed = time.monotonic()
        of = f"/{self.total}" if self.total else ""
        print(f"{self.desc}: {self.count}{of} {self.unit}s, {self.printed - self.started:.0f} s",
              file=sys.stderr, flush=True)

    def close(self) -> None:
        if time.monotonic() - self.started >= PROGRESS_INTERVAL_S:  # a short job needs no line
            self._print()

    def __enter__(self) -> _LogProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _progress(total: int | None, desc: str, unit: str, leave: bool = True) -> tqdm | _LogProgress:
    """A bar on a terminal, progress lines in a log."""
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, leave=leave)
    return _LogProgress(total, desc, unit)


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group; the parent alone handles it and stops the pool.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_stream_job(job: tuple) -> StreamReport:
    return run_stream(*job)


def _run_all(streams: list[Stream], root: Path, settings: PrepareSettings, rewrite: bool = False) -> list[StreamReport]:
    if settings.workers == 1 or len(streams) <= 1:
        # One stream cannot be split across processes (a frame's fate depends on the last kept
        # one), so it runs here with threads for the resizing and writing, and a per-frame bar.
        reports = []
        for stream in streams:
            with _progress(stream.frames.estimated_frames, f"prepare {stream.folder}", "frame", leave=False) as bar:
                # Twice the cores: the writers spend much of their time waiting in fsync.
                reports.append(run_stream(stream, root, settings, bar.update, 2 * settings.workers, rewrite))
        return reports
    # "spawn": the parent may hold torch's thread pools, which do not survive a fork.
    context = multiprocessing.get_context("spawn")
    workers = min(settings.workers, len(streams))
    reports = []
    # Leaving the pool's `with` on any exception (an error, Ctrl-C, SIGTERM) terminates the
    # workers, so none outlives this process; what a killed worker was writing stays a
    # temporary file that the next run removes.
    with context.Pool(workers, initializer=_ignore_sigint) as pool:
        # Two threads a process, so one can resize while the other waits in fsync.
        jobs = [(stream, root, settings, None, 2, rewrite) for stream in streams]
        with _progress(len(jobs), "prepare", "stream") as bar:
            for report in pool.imap_unordered(_run_stream_job, jobs):
                reports.append(report)
                bar.update()
    return reports


def package_list(name: str) -> list[str]:
    """Non-empty lines of a text file shipped in `vid2depth/resources/`."""
    text = resources.files("vid2depth").joinpath("resources", name).read_text()
    return [line.strip() for line in text.splitlines() if line.strip()]


def subsample(items: Sequence, every: int) -> list:
    """Every `every`-th item, starting with the first."""
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    return list(items[::every])
