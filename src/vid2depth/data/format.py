"""The on-disk training format, shared by data preparation and the synthetic world.

It is the layout of the original release, so data prepared by its tools loads too:

    ROOT/
      train.txt, val.txt          one example per line: "FOLDER FRAME_ID"
      FOLDER/FRAME_ID.jpg         the N frames of the example side by side, (H, N*W, 3) RGB
      FOLDER/FRAME_ID_cam.txt     the 3x3 intrinsics of one resized frame, 9 comma-separated
                                  numbers, row-major (fx,0,cx,0,fy,cy,0,0,1)
      FOLDER/FRAME_ID_depth.npy   optional (vid2depth only): float32 (H, N*W) ground-truth depth
                                  of the N frames side by side, metres, 0 where invalid
      manifest.json               optional: counts, settings, skipped inputs

Every file is written to a temporary name in the same folder and renamed into place, and the
image is written last, so an interrupted writer never leaves an example that looks complete.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from vid2depth.fileio import atomic_write

IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".png")
SPLITS: tuple[str, ...] = ("train", "val")
JPEG_QUALITY = 95


class FormatError(ValueError):
    """A file of the training format is missing or malformed; the message names it."""


@dataclass(frozen=True)
class ExampleRef:
    """One line of a split list."""

    folder: str
    frame_id: str

    def image_path(self, root: Path) -> Path:
        """The example's image; `.jpg` unless only a `.png` exists."""
        base = Path(root) / self.folder / self.frame_id
        for suffix in IMAGE_SUFFIXES:
            if base.with_name(base.name + suffix).exists():
                return base.with_name(base.name + suffix)
        return base.with_name(base.name + IMAGE_SUFFIXES[0])

    def cam_path(self, root: Path) -> Path:
        return Path(root) / self.folder / f"{self.frame_id}_cam.txt"

    def depth_path(self, root: Path) -> Path:
        return Path(root) / self.folder / f"{self.frame_id}_depth.npy"

    def name(self) -> str:
        return f"{self.folder}/{self.frame_id}"


def format_intrinsics(K: np.ndarray) -> str:
    """The 9 numbers of a 3x3 matrix as one comma-separated line."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got shape {K.shape}")
    return ",".join(repr(float(x)) for x in K.reshape(-1)) + "\n"


def parse_intrinsics(text: str, source: str) -> np.ndarray:
    """Parse 9 numbers (commas and/or whitespace) into a 3x3 float64 matrix."""
    fields = text.replace(",", " ").split()
    if len(fields) != 9:
        raise FormatError(f"{source}: expected 9 numbers for a 3x3 intrinsics matrix, got {len(fields)}")
    try:
        values = np.array([float(x) for x in fields], dtype=np.float64)
    except ValueError as error:
        raise FormatError(f"{source}: intrinsics are not numbers ({error})") from None
    if not np.all(np.isfinite(values)):
        raise FormatError(f"{source}: intrinsics contain a non-finite value")
    K = values.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FormatError(f"{source}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def read_intrinsics(path: Path) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: intrinsics file is missing")
    return parse_intrinsics(path.read_text(), str(path))


def example_is_complete(root: Path, ref: ExampleRef, with_depth: bool = False) -> bool:
    """True when every file of the example is in place (so a re-run may skip it)."""
    done = ref.image_path(root).is_file() and ref.cam_path(root).is_file()
    return done and (not with_depth or ref.depth_path(root).is_file())


def write_example(
    root: Path,
    ref: ExampleRef,
    frames: Sequence[np.ndarray],
    K: np.ndarray,
    depths: Sequence[np.ndarray] | None = None,
    image_format: str = "jpg",
) -> None:
    """Write one example: frames `(H, W, 3)` uint8 RGB, `K` 3x3 of one frame, optional depths `(H, W)`."""
    if len(frames) < 2:
        raise ValueError(f"{ref.name()}: an example needs at least 2 frames, got {len(frames)}")
    shapes = {np.asarray(f).shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"{ref.name()}: frames differ in shape: {sorted(shapes)}")
    strip = np.concatenate([np.asarray(f, dtype=np.uint8) for f in frames], axis=1)
    if strip.ndim != 3 or strip.shape[2] != 3:
        raise ValueError(f"{ref.name()}: frames must be (H, W, 3) RGB, got {frames[0].shape}")
    root = Path(root)
    if depths is not None:
        if len(depths) != len(frames):
            raise ValueError(f"{ref.name()}: {len(depths)} depth maps for {len(frames)} frames")
        write_example_depth(root, ref, depths, strip.shape[:2])
    text = format_intrinsics(K)
    atomic_write(ref.cam_path(root), lambda f: f.write(text.encode()))
    image = Image.fromarray(strip)
    if image_format == "jpg":
        path = ref.image_path(root).with_suffix(".jpg")
        atomic_write(path, lambda f: image.save(f, format="JPEG", quality=JPEG_QUALITY))
    elif image_format == "png":
        path = ref.image_path(root).with_suffix(".png")
        atomic_write(path, lambda f: image.save(f, format="PNG"))
    else:
        raise ValueError(f"image_format must be 'jpg' or 'png', got {image_format!r}")


def write_example_depth(
    root: Path, ref: ExampleRef, depths: Sequence[np.ndarray], strip_shape: tuple[int, int] | None = None
) -> None:
    """Write the ground-truth depth of one example: one `(H, W)` map per frame, metres, 0 = unknown.

    Args:
        strip_shape: `(H, N * W)` of the example's image, checked when given.
    """
    depth_strip = np.concatenate([np.asarray(d, dtype=np.float32) for d in depths], axis=1)
    if strip_shape is not None and depth_strip.shape != tuple(strip_shape):
        raise ValueError(f"{ref.name()}: depth shape {depth_strip.shape} != image {tuple(strip_shape)}")
    atomic_write(ref.depth_path(root), lambda f: np.save(f, depth_strip))


def read_example_image(root: Path, ref: ExampleRef, num_frames: int) -> list[np.ndarray]:
    """Read and split an example image into `num_frames` frames `(H, W, 3)` uint8."""
    path = ref.image_path(root)
    if not path.is_file():
        raise FormatError(f"{path}: image file is missing")
    try:
        with Image.open(path) as image:
            strip = np.asarray(image.convert("RGB"))
    except Exception as error:  # PIL raises many types for truncated or corrupt files
        raise FormatError(f"{path}: cannot read image ({error})") from None
    height, width = strip.shape[:2]
    if width % num_frames:
        raise FormatError(f"{path}: width {width} is not a multiple of {num_frames} frames")
    return np.split(strip, num_frames, axis=1)


def read_example_depth(root: Path, ref: ExampleRef, num_frames: int) -> list[np.ndarray] | None:
    """Ground-truth depth `(H, W)` float32 per frame, or None where the dataset has none."""
    path = ref.depth_path(root)
    if not path.is_file():
        return None
    try:
        strip = np.load(path, allow_pickle=False)
    except Exception as error:
        raise FormatError(f"{path}: cannot read depth ({error})") from None
    if strip.ndim != 2 or strip.shape[1] % num_frames:
        raise FormatError(f"{path}: depth shape {strip.shape} does not hold {num_frames} frames")
    return np.split(strip.astype(np.float32), num_frames, axis=1)


def write_split(root: Path, split: str, refs: Iterable[ExampleRef]) -> Path:
    lines = "".join(f"{r.folder} {r.frame_id}\n" for r in refs)
    path = Path(root) / f"{split}.txt"
    atomic_write(path, lambda f: f.write(lines.encode()))
    return path


def read_split(root: Path, split: str) -> list[ExampleRef]:
    """Read `ROOT/SPLIT.txt`; raises FormatError if it is missing, malformed or empty."""
    path = Path(root) / f"{split}.txt"
    if not path.is_file():
        raise FormatError(f"{path}: split list is missing")
    refs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 2:
            raise FormatError(f"{path}:{number}: expected 'FOLDER FRAME_ID', got {line!r}")
        refs.append(ExampleRef(fields[0], fields[1]))
    if not refs:
        raise FormatError(f"{path}: split list is empty")
    return refs


def write_manifest(root: Path, manifest: dict) -> Path:
    path = Path(root) / "manifest.json"
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    atomic_write(path, lambda f: f.write(text.encode()))
    return path


def write_kitti_poses(path: Path, poses: np.ndarray) -> None:
    """Write `(N, 4, 4)` poses as KITTI odometry lines: the 12 numbers of each 3x4 `[R | t]`,
    row-major (the format of `poses/NN.txt`, which evo's `kitti` reader takes)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {poses.shape}")
    lines = "".join(" ".join(f"{x:.12e}" for x in pose[:3].reshape(-1)) + "\n" for pose in poses)
    atomic_write(Path(path), lambda f: f.write(lines.encode()))


def read_kitti_poses(path: Path) -> np.ndarray:
    """Poses `(N, 4, 4)` float64 from KITTI odometry lines (12 numbers a line, 3x4 row-major)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: poses file is missing")
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            raise FormatError(f"{path}:{number}: poses must be numbers, got {line.strip()!r}") from None
        if len(values) != 12 or not np.all(np.isfinite(values)):
            raise FormatError(f"{path}:{number}: expected 12 finite numbers (a 3x4 pose), got {len(values)}")
        pose = np.eye(4)
        pose[:3] = np.reshape(values, (3, 4))
        poses.append(pose)
    if not poses:
        raise FormatError(f"{path}: no poses")
    return np.stack(poses)


def read_manifest(root: Path) -> dict | None:
    path = Path(root) / "manifest.json"
    return json.loads(path.read_text()) if path.is_file() else None


def intrinsics_known(root: Path) -> bool:
    """False when `root`'s manifest.json says its intrinsics are nominal (`prepare video
    --unknown-intrinsics`); data without a readable manifest counts as known, as the release's."""
    try:
        manifest = read_manifest(root)
    except ValueError:
        return True
    return not (isinstance(manifest, dict) and manifest.get("intrinsics_known") is False)
