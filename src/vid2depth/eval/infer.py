"""Running the trained networks: depth for images, ego-motion for frame sequences.

Frames are RGB uint8 arrays `(H, W, 3)` of any size; they are resized to the size the model was
trained at (the checkpoint's ``data.height x data.width``) before the networks see them.
Depth is the network's, up to an unknown global scale (monocular training).
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm import tqdm

from vid2depth.data.format import write_kitti_poses
from vid2depth.data.prepare import View, fit_frame
from vid2depth.data.video import IMAGE_SUFFIXES, VIDEO_SUFFIXES
from vid2depth.eval.pose import chain_trajectory, pose_vectors_to_matrices, snippet_starts, write_tum_trajectory
from vid2depth.eval.visualize import colorize_depth, disparity_vmax, plot_trajectory, write_ply, write_video
from vid2depth.geometry.camera import backproject, intrinsics_from_hfov, invert_intrinsics, make_intrinsics, scale_intrinsics
from vid2depth.models import disp_to_depth

DEFAULT_BATCH_SIZE = 8
DEFAULT_HFOV_DEG = 50.9
"""Horizontal field of view assumed for point clouds when neither the user nor the checkpoint
gives intrinsics: the phone camera of the paper's bike videos (principal point at the centre)."""
OUTPUT_PATTERNS: tuple[str, ...] = (
    "depth", "depth.mp4", "trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.png", "cloud_*.ply", "summary.json",
)
"""Everything `infer_to_files` may write into its output folder."""


def model_device(model: nn.Module, device: str | torch.device | None = None) -> torch.device:
    """The given device, else the one the model's parameters (or buffers) are on; the CPU for a
    model that has neither.

    Following the model rather than "CUDA when available" keeps a model loaded on the CPU or on
    `cuda:1` working on a machine whose first GPU is elsewhere.
    """
    if device is not None:
        return torch.device(device)
    tensor = next(itertools.chain(model.parameters(), model.buffers()), None)
    return torch.device("cpu") if tensor is None else tensor.device


def read_image(path: str | Path) -> np.ndarray:
    """An image file as RGB uint8 `(H, W, 3)`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except OSError as error:
        raise ValueError(f"{path}: not a readable image ({error})") from None


def read_video(path: str | Path) -> tuple[list[np.ndarray], float]:
    """All frames of a video as RGB uint8 `(H, W, 3)`, and its frame rate."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"video {path} does not exist")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            fps = float(stream.average_rate) if stream.average_rate else 10.0
            frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
    except (av.FFmpegError, IndexError) as error:
        raise ValueError(f"{path}: not a readable video ({error})") from None
    if not frames:
        raise ValueError(f"{path}: the video has no frames")
    return frames, fps


def load_frames(path: str | Path) -> tuple[list[np.ndarray], list[str], float | None]:
    """Frames from an image file, a folder of images (sorted by name) or a video file.

    Returns:
        (frames, sources, fps): `sources` names where each frame came from (the image file, or
        ``VIDEO#INDEX``); fps is None unless the input is a video.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        frames = [read_image(p) for p in files]
        shapes = {f.shape for f in frames}
        if len(shapes) != 1:
            raise ValueError(f"{path}: the images differ in size: {sorted(shapes)}")
        return frames, [str(p) for p in files], None
    if not path.exists():
        raise FileNotFoundError(f"input {path} does not exist")
    suffix = path.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        frames, fps = read_video(path)
        return frames, [f"{path}#{i}" for i in range(len(frames))], fps
    if suffix in IMAGE_SUFFIXES:
        return [read_image(path)], [str(path)], None
    raise ValueError(
        f"{path}: unknown input type {suffix!r}; give an image ({', '.join(IMAGE_SUFFIXES)}), "
        f"a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})"
    )


def resize_frames(images: Sequence[np.ndarray] | np.ndarray, height: int, width: int) -> np.ndarray:
    """RGB uint8 images `(N, H, W, 3)` resized to `(N, height, width, 3)` uint8.

    Exactly as `vid2depth prepare` resizes training frames (`vid2depth.data.prepare.fit_frame`:
    antialiased, pixel centres mapped by docs/conventions.md), so the networks see test frames
    as they saw training frames.
    """
    out = []
    for index, image in enumerate(images):
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image {index} must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        out.append(fit_frame(image, View("", 0, 0, *image.shape[:2]), height, width))
    if not out:
        raise ValueError("no images given")
    return np.stack(out)


def images_to_tensor(images: Sequence[np.ndarray] | np.ndarray, height: int, width: int) -> torch.Tensor:
    """RGB uint8 images `(N, H, W, 3)` -> float `(N, 3, height, width)` in [0, 1], resized by `resize_frames`."""
    batch = resize_frames(images, height, width)
    return torch.from_numpy(batch).permute(0, 3, 1, 2).float() / 255.0


@torch.no_grad()
def predict_depth(
    depth_net: nn.Module,
    images: Sequence[np.ndarray] | np.ndarray,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> np.ndarray:
    """Depth `(N, height, width)` float32 for RGB uint8 images `(N, H, W, 3)`, at the model's size.

    `device` None runs where `depth_net` is (`model_device`), as every helper here."""
    device = model_device(depth_net, device)
    depth_net.eval()
    out = []
    for start in tqdm(range(0, len(images), batch_size), desc="depth", disable=not progress):
        batch = images_to_tensor(images[start : start + batch_size], height, width).to(device)
        disp = depth_net(batch)[0]  # (B, 1, height, width), the full-resolution head
        out.append(disp_to_depth(disp)[:, 0].float().cpu().numpy())
    if not out:
        raise ValueError("no images to predict depth for")
    return np.concatenate(out)


@torch.no_grad()
def predict_snippet_motions(
    pose_net: nn.Module,
    frames: Sequence[np.ndarray] | np.ndarray,
    starts: Sequence[int],
    seq_length: int,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> np.ndarray:
    """Ego-motion of the snippets ``frames[s : s + seq_length]`` for each start s.

    Returns:
        `(S, seq_length - 1, 4, 4)` float64; entry ``[i, k]`` is ``T_k_{k+1}`` inside snippet i.
    """
    device = model_device(pose_net, device)
    pose_net.eval()
    out = []
    for begin in tqdm(range(0, len(starts), batch_size), desc="ego-motion", disable=not progress):
        chunk = starts[begin : begin + batch_size]
        # Only the frames this batch of snippets spans are converted, each once.
        first, last = min(chunk), max(chunk) + seq_length
        resized = images_to_tensor(frames[first:last], height, width)  # (last - first, 3, height, width)
        stacks = torch.stack([resized[s - first : s - first + seq_length].reshape(-1, height, width) for s in chunk])
        vectors = pose_net(stacks.to(device)).double().cpu().numpy()  # (B, L-1, 6)
        out.append(pose_vectors_to_matrices(vectors.reshape(-1, 6)).reshape(len(chunk), seq_length - 1, 4, 4))
    return np.concatenate(out)


def snippet_poses(motions: np.ndarray) -> np.ndarray:
    """`(S, L-1, 4, 4)` motions -> `(S, L, 4, 4)` poses relative to each snippet's first frame."""
    return np.stack([chain_trajectory(m) for m in motions])


def predict_trajectory(
    pose_net: nn.Module,
    frames: Sequence[np.ndarray] | np.ndarray,
    seq_length: int,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
) -> np.ndarray:
    """The camera trajectory ``T_0_k`` `(N, 4, 4)` of a frame sequence, up to scale.

    The sequence is covered by snippets of `seq_length` frames that share their end frames
    (starts 0, L-1, 2(L-1), ...), plus, when those do not reach the final frame, one snippet
    ending there. Each motion ``T_k_{k+1}`` is taken from one snippet (the later one where two
    overlap), then all are chained.
    """
    num_frames = len(frames)
    snippet_starts(num_frames, seq_length)  # raises for too short a sequence
    step = seq_length - 1
    starts = list(range(0, num_frames - seq_length + 1, step))
    if starts[-1] + seq_length < num_frames:
        starts.append(num_frames - seq_length)
    motions_per_snippet = predict_snippet_motions(
        pose_net, frames, starts, seq_length, height, width, device, batch_size, progress
    )
    motions = np.empty((num_frames - 1, 4, 4))
    for start, snippet in zip(starts, motions_per_snippet):
        motions[start : start + step] = snippet
    return chain_trajectory(motions)


def point_cloud(depth: np.ndarray, image: np.ndarray, K: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Coloured point cloud of one frame: depth `(H, W)`, RGB uint8 `(H, W, 3)`, `K` `(3, 3)` of that size.

    Returns:
        points `(H*W, 3)` in the camera frame and colours `(H*W, 3)` uint8, row-major pixel order.
    """
    depth_t = torch.as_tensor(np.asarray(depth, dtype=np.float64))[None, None]
    points = backproject(depth_t, invert_intrinsics(K.to(torch.float64))[None])[0]  # (H, W, 3)
    return points.reshape(-1, 3).numpy(), np.asarray(image, dtype=np.uint8).reshape(-1, 3)


def checkpoint_intrinsics(state: dict) -> tuple[np.ndarray, str] | None:
    """The camera a checkpoint knows, `(3, 3)` at its training frame size, and where it came from:
    the intrinsics it learned (`model.learn_intrinsics`), else the training data's (the median
    of the examples' `_cam.txt`); None for checkpoints older than both."""
    for key, source in (("learned_intrinsics", "learned"), ("train_intrinsics", "training data")):
        if state.get(key) is not None:
            return np.asarray(state[key], dtype=np.float64), source
    return None


def frame_name(index: int) -> str:
    """The output name of frame `index` of any input (an image, a folder or a video)."""
    return f"frame_{index:06d}"


def frame_intrinsics(
    input_height: int,
    input_width: int,
    height: int,
    width: int,
    intrinsics: Sequence[float] | None = None,
    hfov_deg: float | None = None,
    train_intrinsics: np.ndarray | None = None,
) -> torch.Tensor:
    """`(3, 3)` intrinsics at the model size, from the first given of: ``(fx, fy, cx, cy)`` of the
    input image, a field of view, the training data's `(3, 3)` intrinsics at the model size, and
    `DEFAULT_HFOV_DEG`."""
    if intrinsics is None:
        if hfov_deg is None and train_intrinsics is not None:
            return torch.as_tensor(np.asarray(train_intrinsics, dtype=np.float32))
        return intrinsics_from_hfov(width, height, DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg)
    if len(intrinsics) != 4:
        raise ValueError(f"intrinsics must be fx, fy, cx, cy (4 numbers), got {len(intrinsics)}")
    K = make_intrinsics(*[float(x) for x in intrinsics])
    return scale_intrinsics(K, width / input_width, height / input_height)


def infer_to_files(
    depth_net: nn.Module,
    pose_net: nn.Module,
    num_frames: int,
    height: int,
    width: int,
    input_path: str | Path,
    output_dir: str | Path,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    ply_frames: Sequence[int] = (),
    intrinsics: Sequence[float] | None = None,
    hfov_deg: float | None = None,
    fps: float | None = None,
    progress: bool = True,
    train_intrinsics: np.ndarray | None = None,
    overwrite: bool = False,
) -> dict:
    """Depth (and, for sequences, ego-motion) for an image, a folder of images or a video.

    Writes to `output_dir`:

    - ``depth/NAME.npy`` float32 depth at the model size (up to scale), ``depth/NAME.png`` its
      colour map (near is bright; one colour scale for all frames of the input);
    - for a video: ``depth.mp4``, the resized input above its colour-mapped depth;
    - for `num_frames` frames or more: ``trajectory_kitti.txt`` (KITTI odometry format),
      ``trajectory_tum.txt`` (TUM format; timestamps from the video's frame rate, else `fps`,
      else the frame index) and ``trajectory.png`` (top view); camera-to-first-camera poses;
    - ``cloud_NAME.ply`` for each frame index in `ply_frames`, with `intrinsics`, else
      `hfov_deg`, else `train_intrinsics` (the checkpoint's), else `DEFAULT_HFOV_DEG`.

    NAME is `frame_name(index)` for every kind of input; ``summary.json`` maps each to its source.
    A folder that holds an earlier run's outputs is refused, or with `overwrite` emptied of
    them first, so that outputs of two runs never mix.

    Returns:
        a summary dict (also written as ``summary.json``).
    """
    if hfov_deg is not None and not 0 < hfov_deg < 180:
        raise ValueError(f"--hfov must be in (0, 180) degrees, got {hfov_deg}")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"--fps must be a positive frame rate, got {fps}")
    if intrinsics is not None:
        if len(intrinsics) != 4 or not all(math.isfinite(x) for x in intrinsics) or min(intrinsics[:2]) <= 0:
            raise ValueError(f"--intrinsics must be 4 finite numbers FX,FY,CX,CY with FX, FY > 0, got {intrinsics}")
    output_dir = Path(output_dir)
    earlier = earlier_outputs(output_dir)
    if earlier and not overwrite:
        raise ValueError(
            f"{output_dir}: holds an earlier run's outputs ({', '.join(p.name for p in earlier[:3])}"
            f"{', ...' if len(earlier) > 3 else ''}); pass --overwrite to replace them or choose another --out"
        )
    frames, sources, video_fps = load_frames(input_path)
    names = [frame_name(i) for i in range(len(frames))]
    for index in ply_frames:
        if not 0 <= index < len(frames):
            raise ValueError(f"point-cloud frame {index} is out of range: the input has {len(frames)} frames")
    for path in earlier:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    depth_dir = output_dir / "depth"
    depth_dir.mkdir(parents=True, exist_ok=True)
    depths = predict_depth(depth_net, frames, height, width, device, batch_size, progress)
    # One colour scale for the whole input, so that frames of a sequence compare.
    vmax = disparity_vmax(depths)
    colored = []
    for name, depth in zip(names, depths):
        np.save(depth_dir / f"{name}.npy", depth.astype(np.float32))
        color = colorize_depth(depth, vmax=vmax)
        Image.fromarray(color).save(depth_dir / f"{name}.png")
        colored.append(color)
    summary: dict = {"input": str(input_path), "frames": len(frames), "input_size": list(frames[0].shape[:2]),
                     "model_size": [height, width], "sources": dict(zip(names, sources)), "outputs": {}}
    summary["outputs"]["depth"] = str(depth_dir)
    small = resize_frames(frames, height, width) if (video_fps is not None or ply_frames) else None
    if video_fps is not None:
        video_path = output_dir / "depth.mp4"
        write_video(video_path, [np.concatenate([im, c], axis=0) for im, c in zip(small, colored)], video_fps)
        summary["outputs"]["video"] = str(video_path)
    if len(frames) >= num_frames:
        trajectory = predict_trajectory(pose_net, frames, num_frames, height, width, device, batch_size, progress)
        rate = video_fps or fps
        timestamps = np.arange(len(frames)) / rate if rate else np.arange(len(frames), dtype=np.float64)
        write_kitti_poses(output_dir / "trajectory_kitti.txt", trajectory)
        write_tum_trajectory(output_dir / "trajectory_tum.txt", trajectory, timestamps)
        plot_trajectory(output_dir / "trajectory.png", [trajectory], ["predicted (up to scale)"])
        summary["outputs"]["trajectory"] = [
            str(output_dir / f) for f in ("trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.png")
        ]
    if ply_frames:
        input_height, input_width = frames[0].shape[:2]
        K = frame_intrinsics(input_height, input_width, height, width, intrinsics, hfov_deg, train_intrinsics)
        summary["outputs"]["point_clouds"] = []
        for index in ply_frames:
            points, colors = point_cloud(depths[index], small[index], K)
            path = output_dir / f"cloud_{names[index]}.ply"
            write_ply(path, points, colors)
            summary["outputs"]["point_clouds"].append(str(path))
    (output_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def earlier_outputs(output_dir: Path) -> list[Path]:
    """The files and folders of `OUTPUT_PATTERNS` already in `output_dir`."""
    if not Path(output_dir).is_dir():
        return []
    return sorted(p for pattern in OUTPUT_PATTERNS for p in Path(output_dir).glob(pattern))
