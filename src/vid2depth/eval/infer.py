"""Running the trained networks: depth for images, ego-motion for frame sequences.

Frames are RGB uint8 arrays `(H, W, 3)` of any size. The networks were trained on frames of
the checkpoint's ``data.height x data.width`` (the training size); they are fully
convolutional, so a frame of another aspect is fitted to them by one of `INFER_SHAPES`: at its
own aspect and the training's pixel scale (the default), as the training's crops, or squashed
to the training size. Depth is the network's, up to an unknown global scale (monocular training).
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

from vid2depth.choices import DEFAULT_BATCH_SIZE, DEFAULT_HFOV_DEG, INFER_SHAPES
from vid2depth.data.format import write_kitti_poses
from vid2depth.data.prepare import View, fit_frame, make_views
from vid2depth.data.video import IMAGE_SUFFIXES, VIDEO_SUFFIXES
from vid2depth.eval.pose import chain_trajectory, pose_vectors_to_matrices, snippet_starts, write_tum_trajectory
from vid2depth.eval.visualize import colorize_depth, disparity_vmax, plot_trajectory, write_ply, write_video
from vid2depth.geometry.camera import (
    backproject,
    crop_intrinsics,
    intrinsics_from_hfov,
    invert_intrinsics,
    make_intrinsics,
    scale_intrinsics,
)
from vid2depth.models import disp_to_depth

OUTPUT_PATTERNS: tuple[str, ...] = (
    "depth", "depth.mp4", "trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.png", "cloud_*.ply", "cloud.ply",
    "summary.json",
)
"""Everything `infer_to_files` may write into its output folder."""
SIZE_MULTIPLE = 8
"""Native sizes are multiples of this: the depth network's four disparity heads (1/1 to 1/8 of
the input) then have exactly the input's size halved, as at any training size the default
``loss.num_scales = 4`` allows (`vid2depth.config.frame_size_problem`)."""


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


def checked_images(images: Sequence[np.ndarray] | np.ndarray) -> list[np.ndarray]:
    """The images as arrays, each checked to be RGB uint8 `(H, W, 3)`; ValueError naming the first
    that is not, or for no images."""
    out = []
    for index, image in enumerate(images):
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image {index} must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
        out.append(image)
    if not out:
        raise ValueError("no images given")
    return out


def resize_frames(images: Sequence[np.ndarray] | np.ndarray, height: int, width: int) -> np.ndarray:
    """RGB uint8 images `(N, H, W, 3)` resized to `(N, height, width, 3)` uint8.

    Exactly as `vid2depth prepare` resizes training frames (`vid2depth.data.prepare.fit_frame`:
    antialiased, pixel centres mapped by docs/conventions.md), so the networks see test frames
    as they saw training frames.
    """
    images = checked_images(images)
    return np.stack([fit_frame(image, View("", 0, 0, *image.shape[:2]), height, width) for image in images])


def images_to_tensor(images: Sequence[np.ndarray] | np.ndarray, height: int, width: int) -> torch.Tensor:
    """RGB uint8 images `(N, H, W, 3)` -> float `(N, 3, height, width)` in [0, 1], resized by `resize_frames`."""
    batch = resize_frames(images, height, width)
    return torch.from_numpy(batch).permute(0, 3, 1, 2).float() / 255.0


def native_size(
    input_height: int, input_width: int, train_height: int, train_width: int, scale: float | None = None
) -> tuple[int, int]:
    """`(h, w)`: an `input_height x input_width` frame at its own aspect and the training's pixel scale.

    Both sides are multiplied by one scale `s`: `scale` where given (`focal_scale`, the training
    camera's angle per pixel), else ``train_width / input_width``. The width sets the pixel scale
    because the training frames are full-width: ``prepare --crops three`` cuts full-width crops
    of the training aspect, and KITTI's whole 1242x375 frames resized to 416 wide are 125.6 rows,
    the training's 128 within rounding. Each side is then rounded half up to a multiple of
    `SIZE_MULTIPLE` (at least one), except that a side within half a pixel of the training's
    keeps the training's: the network was trained at that size, and a frame of the training
    aspect comes out at the training size exactly even where that is no multiple of 8 (with a
    training side that is one, the rule is plain rounding).

    Examples: 720x1280 for a 64x208 model: s = 0.1625, 117 rows -> 120x208; KITTI's 375x1242
    for 128x416: s = 0.335, 125.6 rows -> 128x416.
    """
    if min(input_height, input_width, train_height, train_width) < 1:
        raise ValueError(f"sizes must be >= 1, got input {input_height}x{input_width}, "
                         f"training {train_height}x{train_width}")
    s = train_width / input_width if scale is None else scale
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"scale must be a positive finite number, got {scale}")
    return _native_side(input_height * s, train_height), _native_side(input_width * s, train_width)


def _native_side(length: float, train_length: int) -> int:
    """One side of `native_size`: `length` pixels rounded as its docstring says."""
    if abs(length - train_length) < 0.5:
        return train_length
    return max(SIZE_MULTIPLE, math.floor(length / SIZE_MULTIPLE + 0.5) * SIZE_MULTIPLE)


def focal_scale(
    input_height: int,
    input_width: int,
    intrinsics: Sequence[float] | None = None,
    hfov_deg: float | None = None,
    train_intrinsics: np.ndarray | None = None,
) -> float | None:
    """``fx_train / fx_input``, the resize that gives the input frames the training camera's angle
    per pixel, where both cameras are known; None where either is not (`native_size` then scales
    by the width).

    The input's fx is that of `intrinsics` ``(fx, fy, cx, cy)``, else of `hfov_deg` over
    `input_width` pixels; the training's that of `train_intrinsics` `(3, 3)` at the training size.
    """
    if train_intrinsics is None or (intrinsics is None and hfov_deg is None):
        return None
    if intrinsics is not None:
        fx_input = float(intrinsics[0])
    else:
        fx_input = float(intrinsics_from_hfov(input_width, input_height, hfov_deg)[0, 0])
    return float(np.asarray(train_intrinsics, dtype=np.float64)[0, 0]) / fx_input


def check_infer_shape(shape: str) -> None:
    """ValueError unless `shape` is one of `INFER_SHAPES`."""
    if shape not in INFER_SHAPES:
        raise ValueError(f"shape must be one of {INFER_SHAPES}, got {shape!r}")


def output_size(
    shape: str, input_height: int, input_width: int, train_height: int, train_width: int, scale: float | None = None
) -> tuple[int, int]:
    """`(h, w)`: the size depth comes out at, and the ego-motion network sees frames at, for `shape`.

    "squash": the training size. "native": `native_size` with `scale`. "crops": `native_size` by
    the width whatever `scale`: the crops are full-width at the training size, so the width sets
    their pixel scale.
    """
    check_infer_shape(shape)
    if shape == "squash":
        return train_height, train_width
    return native_size(input_height, input_width, train_height, train_width, scale if shape == "native" else None)


def common_output_size(
    images: Sequence[np.ndarray] | np.ndarray,
    shape: str,
    train_height: int,
    train_width: int,
    scale: float | None = None,
) -> tuple[int, int]:
    """The one `output_size` of all `images`; ValueError where frames of different sizes come out
    at different sizes (they would not stack into one array)."""
    sizes = {output_size(shape, *image.shape[:2], train_height, train_width, scale) for image in checked_images(images)}
    if len(sizes) > 1:
        raise ValueError(f"shape {shape!r}: the images come out at different sizes {sorted(sizes)}; give frames of "
                         "one size, or shape 'squash', which brings every frame to the training size")
    return sizes.pop()


def crop_views(input_height: int, input_width: int, train_height: int, train_width: int) -> list[View]:
    """The views of shape "crops": ``make_views(..., crops="three")``, the full-width upper, middle
    and lower crops at the training aspect that ``prepare --crops three`` trains on, or the whole
    frame alone where it is not taller than the training aspect.

    Raises:
        ValueError: for a frame over three crops tall, whose rows between the crops none sees.
    """
    views = make_views(input_height, input_width, train_height, train_width, crops="three")
    for above, below in zip(views, views[1:]):
        if below.top > above.top + above.height:
            raise ValueError(
                f"shape 'crops': a {input_width}x{input_height} frame is over three crops of the training aspect "
                f"({train_width}x{train_height}) tall, so rows between them are in no crop; use shape 'native'"
            )
    return views


def merge_crop_depths(
    depths: np.ndarray, views: Sequence[View], input_height: int, input_width: int, out_height: int, out_width: int
) -> np.ndarray:
    """One depth map `(out_height, out_width)` float32 of a frame from the depths `(V, h, w)` of its
    views (`crop_views`; each view resized to `h x w`, the training size, before the network).

    Each view's depth is sampled bilinearly (pixel centres as docs/conventions.md, clamped to its
    border) at the output pixels whose centres lie in the view, its crop's rows at the output's
    scale; where views overlap, their log depths are averaged (the geometric mean of the depths).
    Log depth, because the networks' errors are relative, a factor at any distance, which a mean
    of logs weighs evenly where a mean of disparities would favour the nearer estimate and one
    of depths the farther; and the mean of log depth is the mean of log disparity negated, so
    the merge reads the same in either.
    """
    depths = np.asarray(depths, dtype=np.float64)
    if depths.ndim != 3 or len(depths) != len(views):
        raise ValueError(f"depths must be (V, h, w) with V = {len(views)} views, got {depths.shape}")
    _, height, width = depths.shape
    # Output pixel centres in input pixels: docs/conventions.md's resize rule, inverted.
    rows = (np.arange(out_height) + 0.5) * input_height / out_height - 0.5  # (out_height,)
    cols = (np.arange(out_width) + 0.5) * input_width / out_width - 0.5  # (out_width,)
    total = np.zeros((out_height, out_width))
    count = np.zeros((out_height, 1))
    for depth, view in zip(depths, views):
        # The same centres in the pixels of this view's depth map.
        v = (rows - view.top + 0.5) * height / view.height - 0.5
        u = (cols - view.left + 0.5) * width / view.width - 0.5
        inside = (v >= -0.5) & (v <= height - 0.5)
        total[inside] += _interpolate_rows(_interpolate_rows(np.log(depth), v[inside]).T, u).T
        count[inside] += 1
    if not count.all():
        raise ValueError(f"the views leave output rows {np.flatnonzero(count == 0).tolist()} uncovered")
    return np.exp(total / count).astype(np.float32)


def _interpolate_rows(array: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """`array` `(H, ...)` linearly interpolated along its first axis at `coords` `(n,)`, clamped to
    `[0, H - 1]` -> `(n, ...)`."""
    coords = np.clip(coords, 0, len(array) - 1)
    low = np.floor(coords).astype(np.int64)
    high = np.minimum(low + 1, len(array) - 1)
    frac = (coords - low).reshape(-1, *([1] * (array.ndim - 1)))
    return array[low] * (1 - frac) + array[high] * frac


def _network_depth(depth_net: nn.Module, images: Sequence[np.ndarray], height: int, width: int,
                   device: torch.device) -> np.ndarray:
    """Depth `(B, height, width)` float32 of the images resized to `height x width`."""
    disp = depth_net(images_to_tensor(images, height, width).to(device))[0]  # (B, 1, height, width): the finest head
    return disp_to_depth(disp)[:, 0].float().cpu().numpy()


@torch.no_grad()
def predict_depth(
    depth_net: nn.Module,
    images: Sequence[np.ndarray] | np.ndarray,
    height: int,
    width: int,
    device: str | torch.device | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    progress: bool = False,
    shape: str = "native",
    scale: float | None = None,
) -> np.ndarray:
    """Depth `(N, h, w)` float32 for RGB uint8 images `(N, H, W, 3)`, by a network trained on
    `height x width` frames.

    `(h, w)` is ``output_size(shape, H, W, height, width, scale)`` (`INFER_SHAPES`): for "native"
    the frame resized to `native_size`, for "squash" to `height x width`; for "crops" the depths of
    `crop_views` at `height x width` merged by `merge_crop_depths`, or, for a frame not taller
    than the training aspect (one view), "native" by the width. Frames of different sizes are
    taken where they come out at one size (`common_output_size`); "crops" takes frames of one
    size. `batch_size` counts frames (for "crops" each call sees their three crops).
    `device` None runs where `depth_net` is (`model_device`), as every helper here."""
    images = checked_images(images)
    out_height, out_width = common_output_size(images, shape, height, width, scale)
    views: list[View] = []
    if shape == "crops":
        input_sizes = {image.shape[:2] for image in images}
        if len(input_sizes) > 1:
            raise ValueError(f"shape 'crops' takes frames of one size, got {sorted(input_sizes)}")
        input_height, input_width = input_sizes.pop()
        views = crop_views(input_height, input_width, height, width)
    device = model_device(depth_net, device)
    depth_net.eval()
    out = []
    for start in tqdm(range(0, len(images), batch_size), desc="depth", disable=not progress):
        chunk = images[start : start + batch_size]
        if len(views) > 1:
            crops = [fit_frame(image, view, height, width) for image in chunk for view in views]
            depth = _network_depth(depth_net, crops, height, width, device)  # (len(chunk) V, height, width)
            depth = depth.reshape(len(chunk), len(views), height, width)
            out.append(np.stack([merge_crop_depths(d, views, input_height, input_width, out_height, out_width)
                                 for d in depth]))
        else:
            out.append(_network_depth(depth_net, chunk, out_height, out_width, device))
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
    shape: str = "native",
    scale: float | None = None,
) -> np.ndarray:
    """Ego-motion of the snippets ``frames[s : s + seq_length]`` for each start s, by a network
    trained on `height x width` frames.

    The network sees the frames at ``output_size(shape, ...)``, the size depth comes out at: the
    native size for "native" (with `scale`) and "crops" (by the width), the training size for
    "squash". It is fully convolutional with a global average at its end (`PoseNet._motion`), so
    it takes any size, and no `model.pose_input` needs the training size: the "affine_flow" and
    "refined_affine_flow" inputs are the image motions of the frames it sees, their shifts in
    pixels (a turn's, which the native size keeps at the training's pixel scale on both axes and
    squash only across) and their linear part per half width, the training's at the native size
    by the width; under a focal `scale` the width differs, and the roll that linear part
    measures reads ``w / train_width`` times larger in the affine layer.

    Returns:
        `(S, seq_length - 1, 4, 4)` float64; entry ``[i, k]`` is ``T_k_{k+1}`` inside snippet i.
    """
    net_height, net_width = common_output_size(frames, shape, height, width, scale)
    device = model_device(pose_net, device)
    pose_net.eval()
    out = []
    for begin in tqdm(range(0, len(starts), batch_size), desc="ego-motion", disable=not progress):
        chunk = starts[begin : begin + batch_size]
        # Only the frames this batch of snippets spans are converted, each once.
        first, last = min(chunk), max(chunk) + seq_length
        resized = images_to_tensor(frames[first:last], net_height, net_width)  # (last - first, 3, h, w)
        stacks = torch.stack(
            [resized[s - first : s - first + seq_length].reshape(-1, net_height, net_width) for s in chunk]
        )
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
    shape: str = "native",
    scale: float | None = None,
) -> np.ndarray:
    """The camera trajectory ``T_0_k`` `(N, 4, 4)` of a frame sequence, up to scale.

    The sequence is covered by snippets of `seq_length` frames that share their end frames
    (starts 0, L-1, 2(L-1), ...), plus, when those do not reach the final frame, one snippet
    ending there. Each motion ``T_k_{k+1}`` is taken from one snippet (the later one where two
    overlap), then all are chained. `shape` and `scale`: as `predict_snippet_motions`.
    """
    num_frames = len(frames)
    snippet_starts(num_frames, seq_length)  # raises for too short a sequence
    step = seq_length - 1
    starts = list(range(0, num_frames - seq_length + 1, step))
    if starts[-1] + seq_length < num_frames:
        starts.append(num_frames - seq_length)
    motions_per_snippet = predict_snippet_motions(
        pose_net, frames, starts, seq_length, height, width, device, batch_size, progress, shape, scale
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
    train_size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """`(3, 3)` intrinsics of the input frames resized to `height x width` (the output size), from
    the first given of: ``(fx, fy, cx, cy)`` of the input frames, their horizontal field of view,
    the training camera `train_intrinsics` `(3, 3)` at `train_size` (default `height x width`),
    and `DEFAULT_HFOV_DEG`.

    The input's camera is scaled by the resize, ``(width / input_width, height / input_height)``.
    The training camera is scaled by ``width / train_width`` on both axes, its frame taken for the
    middle full-width crop of the output frame (the training frames were such crops, and
    `native_size` keeps their pixel scale): its principal point moves down by half the rows the
    output has beyond it.
    """
    if intrinsics is None and hfov_deg is None and train_intrinsics is not None:
        train_height, train_width = (height, width) if train_size is None else train_size
        k = width / train_width
        K = scale_intrinsics(torch.as_tensor(np.asarray(train_intrinsics, dtype=np.float32)), k, k)
        return crop_intrinsics(K, 0.0, -(height - train_height * k) / 2)
    if intrinsics is None:
        K = intrinsics_from_hfov(input_width, input_height, DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg)
    elif len(intrinsics) != 4:
        raise ValueError(f"intrinsics must be fx, fy, cx, cy (4 numbers), got {len(intrinsics)}")
    else:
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
    shape: str = "native",
    pose_every: int = 1,
    fused_cloud_every: int | None = None,
) -> dict:
    """Depth (and, for sequences, ego-motion) for an image, a folder of images or a video, by
    networks trained on `height x width` frames (the model size).

    `shape` (`INFER_SHAPES`) says how the frames meet the networks and so the output size
    (`output_size`): for "native", the default, the frames' own aspect at the training's pixel
    scale, set by ``fx_train / fx_input`` where both the input's camera (`intrinsics` or
    `hfov_deg`) and the training's (`train_intrinsics`) are known (`focal_scale`), else by the
    width; for "crops" the same size by the width; for "squash" the model size. Writes to
    `output_dir`, at the output size:

    - ``depth/NAME.npy`` float32 depth (up to scale), ``depth/NAME.png`` its colour map (near is
      bright; one colour scale for all frames of the input);
    - for a video: ``depth.mp4``, the resized input above its colour-mapped depth;
    - for `num_frames` frames or more: ``trajectory_kitti.txt`` (KITTI odometry format),
      ``trajectory_tum.txt`` (TUM format; timestamps from the video's frame rate, else `fps`,
      else the frame index) and ``trajectory.png`` (top view); camera-to-first-camera poses of
      every `pose_every`-th frame (0, N, 2N, ...; ``summary["trajectory_frames"]``), the stride
      the pose network was trained at (a model trained on every 3rd frame reads the motion
      between frames 3 apart);
    - ``cloud.ply`` with `fused_cloud_every` k: one fused point cloud of every k-th trajectory
      frame, each frame's depth moved by its pose into the first frame's coordinates
      (`vid2depth.eval.fuse.fuse_point_cloud`; depth and motion share the one monocular scale);
    - ``cloud_NAME.ply`` for each frame index in `ply_frames`, with `intrinsics`, else
      `hfov_deg`, else `train_intrinsics` (the checkpoint's), else `DEFAULT_HFOV_DEG`, brought
      to the output size by `frame_intrinsics`.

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
    check_infer_shape(shape)
    if pose_every < 1:
        raise ValueError(f"--pose-every must be >= 1, got {pose_every}")
    if fused_cloud_every is not None and fused_cloud_every < 1:
        raise ValueError(f"--fused-cloud must be >= 1 (every k-th trajectory frame), got {fused_cloud_every}")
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
    keyframes = list(range(0, len(frames), pose_every))
    if fused_cloud_every is not None and len(keyframes) < num_frames:
        raise ValueError(f"a fused cloud needs a trajectory: {len(keyframes)} frame(s) at --pose-every {pose_every}, "
                         f"fewer than the model's {num_frames}")
    input_height, input_width = frames[0].shape[:2]
    scale = focal_scale(input_height, input_width, intrinsics, hfov_deg, train_intrinsics)
    out_height, out_width = output_size(shape, input_height, input_width, height, width, scale)
    views = crop_views(input_height, input_width, height, width) if shape == "crops" else None
    for path in earlier:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    depth_dir = output_dir / "depth"
    depth_dir.mkdir(parents=True, exist_ok=True)
    depths = predict_depth(depth_net, frames, height, width, device, batch_size, progress, shape, scale)
    # One colour scale for the whole input, so that frames of a sequence compare.
    vmax = disparity_vmax(depths)
    colored = []
    for name, depth in zip(names, depths):
        np.save(depth_dir / f"{name}.npy", depth.astype(np.float32))
        color = colorize_depth(depth, vmax=vmax)
        Image.fromarray(color).save(depth_dir / f"{name}.png")
        colored.append(color)
    summary: dict = {"input": str(input_path), "frames": len(frames), "input_size": [input_height, input_width],
                     "model_size": [height, width], "shape": shape, "output_size": [out_height, out_width],
                     "sources": dict(zip(names, sources)), "outputs": {"depth": str(depth_dir)}}
    if shape != "squash":
        # How the native size's pixel scale was set (`focal_scale`, else the width).
        summary["scale_from"] = "width" if shape == "crops" or scale is None else "focal length"
    if views is not None:
        summary["crops"] = len(views)
    wanted = video_fps is not None or ply_frames or fused_cloud_every is not None
    small = resize_frames(frames, out_height, out_width) if wanted else None
    if video_fps is not None:
        video_path = output_dir / "depth.mp4"
        write_video(video_path, [np.concatenate([im, c], axis=0) for im, c in zip(small, colored)], video_fps)
        summary["outputs"]["video"] = str(video_path)
    K = frame_intrinsics(
        input_height, input_width, out_height, out_width, intrinsics, hfov_deg, train_intrinsics, (height, width)
    )
    if len(keyframes) >= num_frames:
        trajectory = predict_trajectory(
            pose_net, [frames[i] for i in keyframes], num_frames, height, width, device, batch_size, progress, shape,
            scale,
        )
        rate = video_fps or fps
        index = np.asarray(keyframes, dtype=np.float64)
        timestamps = index / rate if rate else index
        write_kitti_poses(output_dir / "trajectory_kitti.txt", trajectory)
        write_tum_trajectory(output_dir / "trajectory_tum.txt", trajectory, timestamps)
        plot_trajectory(output_dir / "trajectory.png", [trajectory], ["predicted (up to scale)"])
        summary["outputs"]["trajectory"] = [
            str(output_dir / f) for f in ("trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.png")
        ]
        summary["pose_every"] = pose_every
        summary["trajectory_frames"] = keyframes
        if fused_cloud_every is not None:
            from vid2depth.eval.fuse import fuse_point_cloud, write_fused_ply  # fuse imports this module

            points, colors = fuse_point_cloud(depths[keyframes], small[keyframes], K, trajectory,
                                              every=fused_cloud_every)
            write_fused_ply(output_dir / "cloud.ply", points, colors)
            summary["outputs"]["fused_cloud"] = str(output_dir / "cloud.ply")
            summary["fused_cloud"] = {"every": fused_cloud_every, "points": int(len(points))}
    if ply_frames:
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
