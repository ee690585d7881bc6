"""The names and defaults that the command line shows in its options and `--help`.

They live here, in a module that imports nothing, so that `vid2depth --help` and a command's
parser are built without loading torch, the renderer or matplotlib (seconds on a small CPU). The
modules that use them import them from here.
"""

from __future__ import annotations

import os

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg", ".3gp", ".ts")
IMAGE_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
"""The file endings read as a video and as an image (`vid2depth.data.video`)."""

DEFAULT_BATCH_SIZE = 8
"""Frames per network call in `infer` and `evaluate`."""
DEFAULT_HFOV_DEG = 50.9
"""Horizontal field of view assumed for point clouds when neither the user nor the checkpoint
gives intrinsics: the phone camera of the paper's bike videos (principal point at the centre)."""
INFER_SHAPES: tuple[str, ...] = ("native", "crops", "squash")
"""How a frame meets networks trained on frames of another size (`output_size`): "native", the
whole frame resized to the training's pixel scale at its own aspect (`vid2depth.eval.infer.native_size`);
"crops", the full-width crops at the training aspect that ``prepare --crops three`` trains on, each
resized to the training size, their depths merged into one map at the native size
(`vid2depth.eval.infer.merge_crop_depths`); "squash", the whole frame resized to the training size
whatever its aspect (before there was a choice, the only one: a 1280x720 frame for a 64x208 model is
compressed 1.8 times vertically, unlike any frame the networks trained on)."""

DEFAULT_CAPS: tuple[float, ...] = (80.0, 50.0)
"""The two depth caps of the field's tables, in metres."""
DEFAULT_SEQUENCES: tuple[str, ...] = ("09", "10")
"""The two KITTI odometry test sequences of the paper's Table 2 (SfMLearner's split)."""

MOTION_KINDS: tuple[str, ...] = ("drive", "handheld", "bike")
"""The synthetic world's camera motions (`vid2depth.data.synthetic.trajectory`)."""
SCENE_KINDS: tuple[str, ...] = ("street", "park")
"""The synthetic world's scene kinds (`vid2depth.data.synthetic.scene`)."""
FAMILIES: tuple[str, ...] = ("eval",)
"""The world families; "eval" is the one no recipe may be tuned on."""


def default_workers() -> int:
    """Worker processes of `prepare` (and `fit`'s preparation): one per CPU core."""
    return max(1, os.cpu_count() or 1)
