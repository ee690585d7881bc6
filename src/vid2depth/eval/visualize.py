"""Outputs people open in the tools they already use: colour-mapped depth, trajectory plots,
coloured point clouds (PLY) and MP4 video."""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from matplotlib import colormaps

DISPARITY_PERCENTILE = 95.0
"""The colour scale saturates at this percentile of the disparity, as monodepth2's figures do,
so a few very near pixels do not wash out the rest."""


def disparity_vmax(depth: np.ndarray) -> float:
    """The colour-scale top for depth of any shape: the `DISPARITY_PERCENTILE` of its disparity.

    Computed over a whole sequence it keeps the colours of all frames comparable (no flicker).
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    vmax = float(np.percentile(1.0 / depth[valid], DISPARITY_PERCENTILE)) if valid.any() else 1.0
    return vmax if vmax > 0 else 1.0


def colorize_depth(depth: np.ndarray, cmap: str = "magma", vmax: float | None = None) -> np.ndarray:
    """Colour-map a depth map `(H, W)` to an RGB image `(H, W, 3)` uint8 (near = bright).

    The colours follow disparity ``1 / depth``, scaled to ``[0, vmax]``; `vmax` defaults to
    `disparity_vmax` of this image. Non-positive or non-finite depth is black.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    disp = np.zeros_like(depth)
    disp[valid] = 1.0 / depth[valid]
    vmax = disparity_vmax(depth) if vmax is None else vmax
    rgba = colormaps[cmap](np.clip(disp / vmax, 0.0, 1.0))
    rgb = (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def plot_trajectory(
    path: str | Path,
    trajectories: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    title: str = "Trajectory (top view)",
) -> None:
    """Plot camera-to-world trajectories `(N, 4, 4)` seen from above (x right, z forward) to an image file."""
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt  # imported here: only plotting needs pyplot, and it is slow to import

    labels = [f"trajectory {i}" for i in range(len(trajectories))] if labels is None else list(labels)
    if len(labels) != len(trajectories):
        raise ValueError(f"{len(labels)} labels for {len(trajectories)} trajectories")
    figure, axis = plt.subplots(figsize=(6, 6))
    for poses, label in zip(trajectories, labels):
        poses = np.asarray(poses)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"trajectory {label!r} must have shape (N, 4, 4), got {poses.shape}")
        x, z = poses[:, 0, 3], poses[:, 2, 3]
        axis.plot(x, z, label=label, linewidth=1.5)
        axis.plot(x[:1], z[:1], "o", color=axis.lines[-1].get_color())
    axis.set_xlabel("x (right)")
    axis.set_ylabel("z (forward)")
    axis.set_title(title)
    axis.set_aspect("equal", adjustable="datalim")
    axis.grid(True, alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a point cloud as binary little-endian PLY (MeshLab, CloudCompare, Open3D read it).

    Args:
        points: `(N, 3)` float positions.
        colors: optional `(N, 3)` uint8 RGB.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors shape {colors.shape} != points shape {points.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    vertices = np.empty(len(points), dtype=fields)
    vertices["x"], vertices["y"], vertices["z"] = points.T
    if colors is not None:
        vertices["red"], vertices["green"], vertices["blue"] = colors.astype(np.uint8).T
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(vertices.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a PLY written by `write_ply` -> (points `(N, 3)`, colors `(N, 3)` or None)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if header[:2] != ["ply", "format binary_little_endian 1.0"]:
        raise ValueError(f"{path}: not a binary little-endian PLY")
    count = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    has_color = "property uchar red" in header
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + (
        [("red", "u1"), ("green", "u1"), ("blue", "u1")] if has_color else []
    )
    vertices = np.frombuffer(data[end:], dtype=fields, count=count)
    points = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1)
    colors = np.stack([vertices["red"], vertices["green"], vertices["blue"]], axis=1) if has_color else None
    return points, colors


def write_video(path: str | Path, frames: Sequence[np.ndarray], fps: float = 10.0) -> None:
    """Write RGB frames `(H, W, 3)` uint8 to an H.264 MP4 (odd sizes are padded by one pixel)."""
    if len(frames) == 0:
        raise ValueError("no frames to write")
    height, width = np.asarray(frames[0]).shape[:2]
    # yuv420p needs even sizes.
    pad_h, pad_w = height % 2, width % 2
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height = width + pad_w, height + pad_h
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            frame = np.asarray(frame, dtype=np.uint8)
            if frame.shape != (height, width, 3):
                raise ValueError(f"video frames differ in shape: {frame.shape} vs {(height, width, 3)}")
            if pad_h or pad_w:
                frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
