"""Rendering sequences and writing them as a training dataset with ground truth.

Dataset layout written by `generate_dataset(out, ...)`:

    OUT/
      manifest.json                   settings, scene seeds, counts; "complete": true when done
      train.txt, val.txt, test.txt    example lists ("FOLDER FRAME_ID"), see `vid2depth.data.format`
      <scene>/FRAME_ID.jpg            3 consecutive frames side by side (the middle one is FRAME_ID)
      <scene>/FRAME_ID_cam.txt        intrinsics of one frame
      <scene>/FRAME_ID_depth.npy      ground-truth z-depth of the 3 frames, metres, 0 = sky
      sequences/<scene>/image/%06d.png  every frame, lossless
      sequences/<scene>/depth/%06d.npy  float32 (H, W) z-depth in metres, 0 where invalid (sky)
      sequences/<scene>/poses.txt       camera-to-world poses, KITTI odometry format (12 numbers
                                        a line: the 3x4 [R | t] rows), world = the first camera
      sequences/<scene>/moving/%06d.png only with moving objects: 8-bit mask, non-zero where the
                                        pixel sees a moving vehicle (its depth is the vehicle's at that
                                        frame), the value telling its kind: 64 lead, 128 oncoming,
                                        192 crossing (`KIND_LEVELS`; datasets of older versions
                                        wrote 255 for every vehicle, which reads as kind unknown)
      sequences/<scene>/cam.txt         intrinsics, 9 numbers
      sequences/<scene>/sequence.json   kind, motion, seed, fps
      sequences/<scene>/video.mp4       optional, H.264

Scenes are named `train_000`, `val_000`, `test_000`, ...: validation and test scenes are
separate scenes (not frames held out of a training scene), so nothing leaks between splits. A
scene's content depends only on the settings and (seed, split, index), so adding scenes never
changes existing ones, and `workers` never changes the output. Re-running with the same
settings resumes: complete scenes are skipped.

Depth is z-depth (the camera z of the surface point), as `backproject` in the geometry core
expects; the sky is 0 (invalid). Poses follow docs/conventions.md: `T_world_cam`, so the motion
between frames k and k+1 is `inverse(P_k) @ P_{k+1}`.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from vid2depth.data.format import (
    ExampleRef,
    FormatError,
    example_is_complete,
    format_intrinsics,
    read_kitti_poses as read_poses,
    read_intrinsics,
    read_manifest,
    write_example,
    write_kitti_poses as write_poses,
    write_manifest,
    write_split,
)
from vid2depth.data.synthetic.render import Renderer
from vid2depth.data.synthetic.scene import SCENE_KINDS, TRAVEL_LATERAL, VEHICLE_KINDS, make_scene, make_traffic
from vid2depth.data.synthetic.trajectory import (
    MOTION_KINDS,
    MotionProfile,
    camera_poses,
    motion_profile,
    smooth_noise,
    travel_distances,
)

FRAMES_PER_EXAMPLE = 3
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SynthSettings:
    """What a synthetic sequence looks like (everything but its seed and length)."""

    kind: str = "street"
    """Scene kind: "street" (a driving dataset) or "park" (a path through a park)."""
    motion: str = "drive"
    """Camera motion: "drive" (car, ~1 m/frame, 81 deg FOV), "handheld" (bike, shaky, 50.9 deg, 5 fps)
    or "bike" (the same ride at 30 fps: ~0.3 m and ~0.9 deg per frame)."""
    height: int = 128
    """Frame height, pixels."""
    width: int = 416
    """Frame width, pixels."""
    hfov_deg: float | None = None
    """Horizontal field of view, degrees; None takes the motion's (81 for drive, 50.9 handheld and bike)."""
    camera_height: float | None = None
    """Mean camera height above the ground, metres; None takes the motion's (1.65 for drive, 1.4
    handheld, 1.3 bike). With `camera_pitch_deg` and `hfov_deg`, one motion seen by another's camera."""
    camera_pitch_deg: float | None = None
    """Mean camera pitch, degrees (negative looks down); None takes the motion's (0 for drive, -3
    handheld and bike)."""
    exposure_jitter: float = 0.0
    """Standard deviation of the log exposure gain, varying smoothly from frame to frame; 0 is off."""
    moving_objects: int = 0
    """Moving vehicles per scene (street only; see `scene.make_traffic`); 0 is a static world."""
    every: int = 1
    """Keep every this many frames of the motion (as `prepare video --every` does to a video): the
    frame stride, which multiplies the motion between frames; 1 keeps every frame."""

    def __post_init__(self) -> None:
        if self.kind not in SCENE_KINDS:
            raise ValueError(f"kind must be one of {SCENE_KINDS}, got {self.kind!r}")
        if self.motion not in MOTION_KINDS:
            raise ValueError(f"motion must be one of {MOTION_KINDS}, got {self.motion!r}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"frame size must be positive, got {self.height}x{self.width}")
        if self.hfov_deg is not None and not 0 < self.hfov_deg < 180:
            raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {self.hfov_deg}")
        if self.camera_height is not None and not 0 < self.camera_height < 100:
            raise ValueError(f"camera height must be in (0, 100) metres, got {self.camera_height}")
        if self.camera_pitch_deg is not None and not -45 < self.camera_pitch_deg < 45:
            raise ValueError(f"camera pitch must be in (-45, 45) degrees, got {self.camera_pitch_deg}")
        if not self.exposure_jitter >= 0:
            raise ValueError(f"exposure jitter must be >= 0, got {self.exposure_jitter}")
        if not isinstance(self.moving_objects, (int, np.integer)) or self.moving_objects < 0:
            raise ValueError(f"moving objects must be a non-negative integer, got {self.moving_objects!r}")
        if not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise ValueError(f"every must be a positive integer (a frame stride), got {self.every!r}")
        if self.moving_objects and self.kind != "street":
            raise ValueError(f"moving objects are vehicles on a street; scene kind {self.kind!r} has no road")

    @property
    def field_of_view(self) -> float:
        return motion_profile(self.motion).hfov_deg if self.hfov_deg is None else float(self.hfov_deg)

    def profile(self) -> MotionProfile:
        """The motion's profile with this camera's height and pitch where they are set."""
        profile = motion_profile(self.motion)
        if self.camera_height is not None:
            profile = replace(profile, height=float(self.camera_height))
        if self.camera_pitch_deg is not None:
            profile = replace(profile, pitch_deg=float(self.camera_pitch_deg))
        return profile

    def intrinsics(self) -> np.ndarray:
        """K (3, 3): fx = fy = (W / 2) / tan(hfov / 2), principal point at the image centre."""
        focal = (self.width / 2) / np.tan(np.deg2rad(self.field_of_view) / 2)
        return np.array([[focal, 0.0, (self.width - 1) / 2], [0.0, focal, (self.height - 1) / 2], [0.0, 0.0, 1.0]])


def _check_seed(seed: int) -> int:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


@dataclass
class Sequence:
    """A rendered (or loaded) sequence with its ground truth."""

    frames: np.ndarray  # (N, H, W, 3) uint8 RGB
    depths: np.ndarray  # (N, H, W) float32 z-depth, metres, 0 = invalid
    poses: np.ndarray  # (N, 4, 4) float64 T_world_cam, world = the first camera
    K: np.ndarray  # (3, 3) float64
    fps: float
    moving: np.ndarray | None = None  # (N, H, W) bool, true on moving objects; None for a static world
    vehicle_kind: np.ndarray | None = None
    """(N, H, W) int8: on moving pixels the vehicle's kind (index into `VEHICLE_KINDS`), -1
    elsewhere; None for a static world and for masks that do not tell kinds (older datasets)."""


KIND_LEVELS: tuple[int, ...] = tuple(64 * (k + 1) for k in range(len(VEHICLE_KINDS)))
"""The grey level of each vehicle kind in the `moving/` masks (lead 64, oncoming 128, crossing
192): distinct, visible when the mask is viewed, and all non-zero, so "moving" is "> 0"."""


def render_sequence(
    settings: SynthSettings, num_frames: int, seed: int | np.random.SeedSequence, progress: tqdm | None = None
) -> Sequence:
    """Render `num_frames` frames of a new random scene; deterministic given `seed`.

    The world frame of the returned poses is the first camera's (as in KITTI odometry).
    """
    if num_frames < 1:
        raise ValueError(f"a sequence needs at least 1 frame, got {num_frames}")
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(_check_seed(seed))
    # Children built from the root's key, not root.spawn(), which would change with every call.
    scene_rng, motion_rng, exposure_rng, traffic_rng = (
        np.random.default_rng(np.random.SeedSequence(root.entropy, spawn_key=(*root.spawn_key, j))) for j in range(4)
    )
    motion = settings.profile()
    # The motion at its own frame rate, then every `every`-th frame of it.
    distances = travel_distances(motion, (num_frames - 1) * settings.every + 1, motion_rng)
    scene = make_scene(settings.kind, scene_rng, float(distances[-1]))
    lane = TRAVEL_LATERAL[settings.kind][settings.motion]
    poses = camera_poses(scene.route, motion, distances, lane, motion_rng)[:: settings.every]
    distances = distances[:: settings.every]
    traffic = None
    if settings.moving_objects:
        scene, traffic = make_traffic(traffic_rng, scene, distances, lane, settings.moving_objects)
    gains = np.exp(settings.exposure_jitter * smooth_noise(exposure_rng, num_frames, 2.0))
    K = settings.intrinsics()
    renderer = Renderer(settings.height, settings.width, K)
    frames = np.empty((num_frames, settings.height, settings.width, 3), dtype=np.uint8)
    depths = np.empty((num_frames, settings.height, settings.width), dtype=np.float32)
    kinds = np.full((num_frames, settings.height, settings.width), -1, dtype=np.int8)
    for k in range(num_frames):
        frame_scene = scene if traffic is None else traffic.scene_at(scene, k)
        image, depths[k], kinds[k] = renderer.render_with_labels(frame_scene, poses[k], exposure=float(gains[k]))
        frames[k] = np.round(image * 255.0).astype(np.uint8)
        if progress is not None:
            progress.update(1)
    relative = np.linalg.inv(poses[0]) @ poses
    relative[0] = np.eye(4)  # exactly, rather than up to rounding
    if traffic is None:
        return Sequence(frames, depths, relative, K, motion.fps / settings.every)
    return Sequence(frames, depths, relative, K, motion.fps / settings.every, kinds != -1, kinds)


def write_video(frames: np.ndarray, path: Path, fps: float) -> None:
    """Write frames (N, H, W, 3) uint8 RGB as an H.264 MP4 (yuv420p, so H and W must be even)."""
    import av  # imported here: only video writing needs PyAV

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty (N, H, W, 3) uint8 array, got {frames.shape} {frames.dtype}")
    height, width = frames.shape[1:3]
    if height % 2 or width % 2:
        raise ValueError(f"{path}: yuv420p video needs an even frame size, got {height}x{width}")
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(codec, rate=round(fps))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        if codec == "libx264":
            stream.options = {"crf": "17"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_sequence(directory: Path, sequence: Sequence, info: dict) -> None:
    """Write a sequence in the `sequences/<scene>` layout; poses.txt is written last (completion)."""
    directory = Path(directory)
    (directory / "image").mkdir(parents=True, exist_ok=True)
    (directory / "depth").mkdir(parents=True, exist_ok=True)
    for k, (frame, depth) in enumerate(zip(sequence.frames, sequence.depths)):
        Image.fromarray(frame).save(directory / "image" / f"{k:06d}.png", compress_level=1)
        np.save(directory / "depth" / f"{k:06d}.npy", depth)
    if sequence.moving is not None:
        (directory / "moving").mkdir(exist_ok=True)
        for k, mask in enumerate(sequence.moving):
            if sequence.vehicle_kind is None:
                levels = mask.astype(np.uint8) * 255  # moving, kind unknown
            else:
                # A kind outside VEHICLE_KINDS (a moving object of no kind) is written as unknown.
                known = np.asarray((*KIND_LEVELS, 255), dtype=np.uint8)
                levels = np.where(mask, known[np.clip(sequence.vehicle_kind[k], 0, len(KIND_LEVELS))], 0)
            Image.fromarray(levels.astype(np.uint8)).save(directory / "moving" / f"{k:06d}.png")
    (directory / "cam.txt").write_text(format_intrinsics(sequence.K))
    (directory / "sequence.json").write_text(json.dumps({**info, "fps": sequence.fps}, indent=2) + "\n")
    write_poses(directory / "poses.txt", sequence.poses)


def load_sequence(directory: Path) -> Sequence:
    """Read a sequence written by `write_sequence`; raises FormatError naming a bad file."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: sequence folder is missing")
    poses = read_poses(directory / "poses.txt")
    K = read_intrinsics(directory / "cam.txt")
    info_path = directory / "sequence.json"
    fps = float(json.loads(info_path.read_text())["fps"]) if info_path.is_file() else 10.0
    image_paths = sorted((directory / "image").glob("*.png"))
    depth_paths = sorted((directory / "depth").glob("*.npy"))
    if len(image_paths) != len(poses) or len(depth_paths) != len(poses):
        raise FormatError(f"{directory}: {len(image_paths)} images and {len(depth_paths)} depth maps "
                          f"for {len(poses)} poses")
    frames = []
    for path in image_paths:
        with Image.open(path) as image:
            frames.append(np.asarray(image.convert("RGB")))
    depths = [np.load(path, allow_pickle=False).astype(np.float32) for path in depth_paths]
    if len({f.shape for f in frames}) != 1 or any(d.shape != frames[0].shape[:2] for d in depths):
        raise FormatError(f"{directory}: images and depth maps differ in size")
    moving = None
    if (directory / "moving").is_dir():
        mask_paths = sorted((directory / "moving").glob("*.png"))
        if len(mask_paths) != len(poses):
            raise FormatError(f"{directory}: {len(mask_paths)} moving-object masks for {len(poses)} poses")
        masks = []
        for path in mask_paths:
            with Image.open(path) as mask:
                masks.append(np.asarray(mask.convert("L")))
        if any(m.shape != frames[0].shape[:2] for m in masks):
            raise FormatError(f"{directory}: moving-object masks and images differ in size")
        levels = np.stack(masks)
        moving = levels > 0
        lookup = np.full(256, -1, dtype=np.int8)
        lookup[list(KIND_LEVELS)] = np.arange(len(KIND_LEVELS))
        kinds = lookup[levels]
        # Kinds only where every moving pixel has a kind's level (older datasets wrote 255).
        vehicle_kind = kinds if (kinds[moving] != -1).all() else None
        return Sequence(np.stack(frames), np.stack(depths), poses, K, fps, moving, vehicle_kind)
    return Sequence(np.stack(frames), np.stack(depths), poses, K, fps)


def _scene_complete(out: Path, name: str, num_frames: int) -> bool:
    sequence = out / "sequences" / name
    if not (sequence / "poses.txt").is_file():
        return False
    refs = [ExampleRef(name, f"{k:06d}") for k in range(1, num_frames - 1)]
    return all(example_is_complete(out, ref, with_depth=True) for ref in refs)


def _write_scene(out: Path, render: Callable, info: dict, split: str, index: int, seed: int, num_frames: int,
                 image_format: str, write_videos: bool, progress: tqdm | None = None) -> None:
    """Render scene `index` of `split` with `render(num_frames, seed_sequence, progress)` and write
    its examples and sequence, with `info` in its sequence.json (a worker's job)."""
    name = f"{split}_{index:03d}"
    seed_key = (SPLIT_CODES[split], index)
    sequence = render(num_frames, np.random.SeedSequence(seed, spawn_key=seed_key), progress)
    for k in range(1, num_frames - 1):
        window = slice(k - 1, k + 2)
        write_example(out, ExampleRef(name, f"{k:06d}"), list(sequence.frames[window]), sequence.K,
                      depths=list(sequence.depths[window]), image_format=image_format)
    directory = out / "sequences" / name
    if write_videos:
        directory.mkdir(parents=True, exist_ok=True)
        write_video(sequence.frames, directory / "video.mp4", sequence.fps)
    write_sequence(directory, sequence, {**info, "split": split, "seed_key": [seed, *seed_key]})


def generate_dataset(
    out: Path,
    settings: SynthSettings = SynthSettings(),
    num_scenes: int = 4,
    frames_per_scene: int = 100,
    seed: int = 0,
    num_val_scenes: int = 1,
    num_test_scenes: int = 1,
    write_videos: bool = False,
    overwrite: bool = False,
    image_format: str = "jpg",
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Render scenes and write them as a training dataset with ground truth (layout: module doc).

    Scenes are rendered by `workers` processes in parallel (one scene each at a time); the
    output does not depend on `workers`. Returns the manifest (also written to OUT/manifest.json).

    Raises:
        ValueError: bad counts, or OUT is non-empty and not a dataset with these settings
            (unless `overwrite`, which writes over it without deleting anything else).
    """
    settings_record = asdict(settings)
    # Left out at their defaults, so that a dataset's manifest is what it was before they existed.
    if not settings.moving_objects:
        del settings_record["moving_objects"]
    if settings.every == 1:
        del settings_record["every"]
    for name in ("camera_height", "camera_pitch_deg"):
        if settings_record[name] is None:
            del settings_record[name]
    return write_dataset(
        out, {**settings_record, "hfov_deg": settings.field_of_view}, settings.intrinsics(),
        functools.partial(render_sequence, settings), {"kind": settings.kind, "motion": settings.motion},
        settings.height, settings.width, num_scenes=num_scenes, frames_per_scene=frames_per_scene, seed=seed,
        num_val_scenes=num_val_scenes, num_test_scenes=num_test_scenes, write_videos=write_videos,
        overwrite=overwrite, image_format=image_format, progress=progress, workers=workers,
    )


def write_dataset(
    out: Path,
    record: dict,
    K: np.ndarray,
    render: Callable,
    info: dict,
    height: int,
    width: int,
    num_scenes: int = 4,
    frames_per_scene: int = 100,
    seed: int = 0,
    num_val_scenes: int = 1,
    num_test_scenes: int = 1,
    write_videos: bool = False,
    overwrite: bool = False,
    image_format: str = "jpg",
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """The writer behind `generate_dataset` for any world: scenes rendered by `render(num_frames,
    seed_sequence, progress) -> Sequence` (picklable, for the workers), described in the
    manifest's "synthetic" entry by `record` (with the counts and seed added) and in every
    sequence.json by `info`; `K` (3, 3) is every scene's intrinsics, `height` x `width` the frame size.
    """
    if num_scenes < 1:
        raise ValueError(f"need at least 1 training scene, got {num_scenes}")
    if num_val_scenes < 1 or num_test_scenes < 0:
        raise ValueError(f"need >= 1 validation and >= 0 test scenes, got {num_val_scenes} and {num_test_scenes}")
    if frames_per_scene < FRAMES_PER_EXAMPLE:
        raise ValueError(f"frames per scene must be >= {FRAMES_PER_EXAMPLE} (one example), got {frames_per_scene}")
    _check_seed(seed)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if write_videos and (height % 2 or width % 2):
        raise ValueError(f"videos need an even frame size, got {height}x{width}")
    out = Path(out)
    config = {
        "format_version": FORMAT_VERSION,
        **record,
        "frames_per_scene": frames_per_scene,
        "seed": seed,
        "image_format": image_format,
    }
    previous = read_manifest(out) if out.is_dir() else None
    resuming = previous is not None and previous.get("synthetic") == config
    if out.is_dir() and any(out.iterdir()) and not resuming and not overwrite:
        raise ValueError(f"{out} is not empty and holds no synthetic dataset with these settings; "
                         "choose another output folder or pass --overwrite (overwrite=True)")
    scenes = [(split, i) for split, count in (("train", num_scenes), ("val", num_val_scenes), ("test", num_test_scenes))
              for i in range(count)]
    manifest = {
        "source": "synthetic",
        "synthetic": config,
        "intrinsics": np.asarray(K).tolist(),
        "frames_per_example": FRAMES_PER_EXAMPLE,
        "depth": "z-depth in metres; 0 = invalid (sky)",
        "poses": "T_world_cam, KITTI odometry format, world = first camera of each sequence",
        "scenes": {f"{split}_{i:03d}": {"split": split, "seed_key": [seed, SPLIT_CODES[split], i]} for split, i in scenes},
        "complete": False,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out, manifest)

    splits: dict[str, list[ExampleRef]] = {"train": [], "val": [], "test": []}
    todo = []
    for split, i in scenes:
        name = f"{split}_{i:03d}"
        splits[split].extend(ExampleRef(name, f"{k:06d}") for k in range(1, frames_per_scene - 1))
        video_done = (out / "sequences" / name / "video.mp4").is_file() or not write_videos
        if not (resuming and video_done and _scene_complete(out, name, frames_per_scene)):
            todo.append((out, render, info, split, i, seed, frames_per_scene, image_format, write_videos))
    total = len(scenes) * frames_per_scene
    with tqdm(total=total, initial=total - len(todo) * frames_per_scene, desc="synth", unit="frame",
              disable=not progress) as bar:
        if workers == 1:
            for job in todo:
                _write_scene(*job, progress=bar)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for future in as_completed([pool.submit(_write_scene, *job) for job in todo]):
                    future.result()  # re-raises a worker's error
                    bar.update(frames_per_scene)
    for split, refs in splits.items():
        if refs:
            write_split(out, split, refs)
    manifest["counts"] = {split: len(refs) for split, refs in splits.items()}
    manifest["complete"] = True
    write_manifest(out, manifest)
    return manifest
