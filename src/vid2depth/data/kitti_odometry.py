"""KITTI odometry sequences as training examples.

Layout (the odometry development kit):

    ROOT/sequences/00/image_2/000000.png ...
    ROOT/sequences/00/calib.txt          "P0: 12 numbers" ... "P2: ..." "Tr: ..."
    ROOT/poses/00.txt                    one 3x4 camera-to-world pose (12 numbers) per frame

Camera 2 (left colour) is the stream, folder `odom_NN`, intrinsics `P2[:3, :3]` scaled to the
output size, frame ids the file names (`000123`). Sequences 00-08 are prepared for training
by default; 09 and 10 are held out for the ego-motion evaluation. Poses are not needed for
training; where `poses/NN.txt` exists its line count is checked against the frames, so a
mismatched download is caught here rather than at evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


from vid2depth.data.format import read_kitti_poses as read_poses
from vid2depth.data.kitti_calib import read_odometry_projection
from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    PrepareResult,
    PrepareSettings,
    Stream,
    prepare_streams,
    subsample,
)

TRAIN_SEQUENCES: tuple[str, ...] = tuple(f"{i:02d}" for i in range(9))
HELD_OUT_SEQUENCES: tuple[str, ...] = ("09", "10")


def parse_sequences(text: str) -> tuple[str, ...]:
    """`"00-08"`, `"00,02,05"` or a mix into two-digit sequence names."""
    names: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        first, dash, last = part.partition("-")
        try:
            lo, hi = int(first), int(last) if dash else int(first)
        except ValueError:
            raise ValueError(f"sequences must look like '00-08' or '00,02', got {text!r}") from None
        if lo > hi or lo < 0:
            raise ValueError(f"bad sequence range {part!r}")
        names.extend(f"{i:02d}" for i in range(lo, hi + 1))
    if not names:
        raise ValueError(f"no sequences in {text!r}")
    return tuple(dict.fromkeys(names))


def odometry_streams(root: Path, sequences: Sequence[str] = TRAIN_SEQUENCES, every: int = 1,
                     camera: int = 2) -> tuple[list[Stream], list[dict]]:
    """One stream per requested sequence present under `root/sequences`, and the skipped ones."""
    root = Path(root)
    seq_root = root / "sequences"
    if not seq_root.is_dir():
        raise FileNotFoundError(f"{seq_root}: KITTI odometry 'sequences' folder does not exist")
    streams: list[Stream] = []
    skipped: list[dict] = []
    for name in sequences:
        folder = seq_root / name
        image_dir = folder / f"image_{camera}"
        paths = sorted(image_dir.glob("*.png")) if image_dir.is_dir() else []
        if not paths:
            skipped.append({"input": str(image_dir), "reason": "sequence missing or has no PNG frames"})
            continue
        calib = folder / "calib.txt"
        P = read_odometry_projection(calib, camera)
        pose_file = root / "poses" / f"{name}.txt"
        if pose_file.is_file():
            count = len(read_poses(pose_file))
            if count != len(paths):
                raise ValueError(f"{pose_file}: {count} poses for {len(paths)} frames in {image_dir}")
        kept = subsample(paths, every)
        streams.append(Stream(
            folder=f"odom_{name}",
            input=str(image_dir),
            frames=FileFrames(kept, [p.stem for p in kept]),
            camera=CameraSpec.fixed(P[:, :3], f"{calib} P{camera}"),
        ))
    return streams, skipped


def prepare_kitti_odometry(root: Path, out: Path, settings: PrepareSettings,
                           sequences: Sequence[str] = TRAIN_SEQUENCES, every: int = 1) -> PrepareResult:
    """Prepare the odometry `sequences` under `root` into the training format at `out`."""
    streams, skipped = odometry_streams(root, sequences, every)
    return prepare_streams(
        streams, out, settings, "kitti-odometry", Path(root),
        source_settings={"every": every, "sequences": list(sequences)}, skipped=skipped,
    )
