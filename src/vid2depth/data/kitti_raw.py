"""KITTI raw data (the "synced + rectified" drives) as training examples.

Layout (the raw data's development kit):

    ROOT/2011_09_26/calib_cam_to_cam.txt
    ROOT/2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000000.png ...
    ROOT/2011_09_26/2011_09_26_drive_0001_sync/image_03/data/...

As in the release, cameras 02 and 03 (left and right colour) are separate monocular streams,
folder `DRIVE_sync_02` / `DRIVE_sync_03`; their intrinsics are `P_rect_0X[:3, :3]` scaled to
the output size; the drives of the Eigen test scenes are left out and the published static
frames (the car standing still) are removed (both lists ship in `vid2depth/resources/`).
Frame ids are the file names (`0000000123`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from vid2depth.data.kitti_calib import read_rect_projection
from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    PrepareResult,
    PrepareSettings,
    Stream,
    package_list,
    prepare_streams,
    subsample,
)

CAMERAS: tuple[int, ...] = (2, 3)
DATE_PATTERN = re.compile(r"^\d{4}_\d{2}_\d{2}$")
CALIB_NAME = "calib_cam_to_cam.txt"


def eigen_test_scenes() -> set[str]:
    """Drive names (`2011_09_26_drive_0002`) of the 28 Eigen test scenes."""
    return set(package_list("kitti_test_scenes_eigen.txt"))


def static_frames() -> set[str]:
    """The published static frames as `"DATE DRIVE_sync FRAME"` strings (8044 of them)."""
    return set(package_list("kitti_static_frames.txt"))


def eigen_test_files() -> list[str]:
    """The 697 Eigen test frames, `DATE/DRIVE_sync/image_02/data/FRAME.png`, in the published order."""
    return package_list("kitti_test_files_eigen.txt")


def find_date_folders(root: Path) -> list[Path]:
    """`root` itself if it is a date folder, else its date folders, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: KITTI raw folder does not exist")
    if DATE_PATTERN.match(root.name) and any(root.glob("*_drive_*_sync")):
        return [root]
    dates = sorted(p for p in root.iterdir() if p.is_dir() and DATE_PATTERN.match(p.name))
    if not dates:
        raise ValueError(f"{root}: no KITTI raw date folders (YYYY_MM_DD holding *_drive_*_sync drives) found")
    return dates


def kitti_raw_streams(
    root: Path,
    every: int = 1,
    cameras: Sequence[int] = CAMERAS,
    exclude_scenes: Iterable[str] | None = None,
    static: Iterable[str] | None = None,
) -> tuple[list[Stream], list[dict], dict]:
    """The camera streams of every drive under `root`, with the skipped inputs and counts.

    Args:
        exclude_scenes: drive names to leave out; None means the Eigen test scenes.
        static: `"DATE DRIVE_sync FRAME"` entries to remove; None means the published list.
    Raises:
        CalibrationError: a date folder's `calib_cam_to_cam.txt` is missing or malformed.
    """
    excluded_names = eigen_test_scenes() if exclude_scenes is None else set(exclude_scenes)
    static_set = static_frames() if static is None else set(static)
    streams: list[Stream] = []
    skipped: list[dict] = []
    excluded: list[str] = []
    static_removed = 0
    for date in find_date_folders(root):
        drives = sorted(p for p in date.glob("*_drive_*_sync") if p.is_dir())
        if not drives:
            continue
        calib = date / CALIB_NAME
        projections = {camera: read_rect_projection(calib, camera) for camera in cameras}
        for drive in drives:
            scene = drive.name[: -len("_sync")]
            if scene in excluded_names:
                excluded.append(scene)
                continue
            for camera in cameras:
                image_dir = drive / f"image_{camera:02d}" / "data"
                paths = sorted(image_dir.glob("*.png")) if image_dir.is_dir() else []
                if not paths:
                    skipped.append({"input": str(image_dir), "reason": "no PNG frames (folder missing or empty)"})
                    continue
                kept = [p for p in paths if f"{date.name} {drive.name} {p.stem}" not in static_set]
                static_removed += len(paths) - len(kept)
                kept = subsample(kept, every)
                streams.append(Stream(
                    folder=f"{drive.name}_{camera:02d}",
                    input=str(image_dir),
                    frames=FileFrames(kept, [p.stem for p in kept]),
                    camera=CameraSpec.fixed(projections[camera][:, :3], f"{calib} P_rect_{camera:02d}"),
                ))
    counts = {
        "excluded_test_scene_drives": len(excluded),
        "static_frames_removed_by_list": static_removed,
    }
    return streams, skipped, {"counts": counts, "excluded": sorted(excluded)}


def prepare_kitti_raw(
    root: Path,
    out: Path,
    settings: PrepareSettings,
    every: int = 1,
    cameras: Sequence[int] = CAMERAS,
    exclude_scenes: Iterable[str] | None = None,
    static: Iterable[str] | None = None,
) -> PrepareResult:
    """Prepare KITTI raw drives under `root` into the training format at `out`."""
    streams, skipped, info = kitti_raw_streams(root, every, cameras, exclude_scenes, static)
    result = prepare_streams(
        streams, out, settings, "kitti-raw", Path(root),
        source_settings={"every": every, "cameras": list(cameras)},
        skipped=skipped, counts=info["counts"], extra={"excluded_test_scenes": info["excluded"]},
    )
    return result
