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

Validation examples get sparse ground-truth depth from the velodyne scans where the drives have
them (`velodyne_points/`, `calib_velo_to_cam.txt`), so that validation reports Abs Rel: the
Eigen protocol's projection at full resolution (`vid2depth.eval.kitti_depth`), then each point
mapped through the exact resize to the prepared frame. They come from the training drives only
(the Eigen test scenes are excluded above); training examples get none.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from vid2depth.data.format import ExampleRef, read_split, write_example_depth, write_manifest
from vid2depth.data.kitti_calib import read_rect_projection
from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    PrepareResult,
    PrepareSettings,
    Stream,
    fit_sparse_depth,
    make_views,
    package_list,
    prepare_streams,
    subsample,
)
from vid2depth.eval.kitti_depth import KittiFrame, generate_depth_map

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
    result.manifest["val_depth"] = write_val_depth(streams, Path(out), settings)
    write_manifest(Path(out), result.manifest)
    return result


def _kitti_frame(image_path: Path) -> tuple[Path, KittiFrame]:
    """The KITTI raw root and frame of `ROOT/DATE/DRIVE/image_0C/data/FRAME.png`."""
    image_dir, drive, date = image_path.parents[1], image_path.parents[2], image_path.parents[3]
    return date.parent, KittiFrame(date.name, drive.name, int(image_dir.name[-1]), image_path.stem)


def example_frames(stream: Stream, ref: ExampleRef, seq_length: int) -> list[Path]:
    """The image files of example `ref` of `stream`: its `seq_length` consecutive kept frames
    around the centre frame (an example never spans an unreadable frame, so they are the
    neighbours in the stream's list)."""
    ids = stream.frames.frame_ids
    start = ids.index(ref.frame_id) - seq_length // 2
    return stream.frames.paths[start : start + seq_length]


def write_val_depth(streams: Sequence[Stream], out: Path, settings: PrepareSettings) -> dict:
    """Sparse velodyne depth `(H, W)` per frame for every example of `out/val.txt`, at the
    prepared size; removes any depth file a training example holds from an earlier split.

    Written only when every validation frame has its scan and calibration, so that the whole
    split either has ground truth or has none (`ExampleDataset` decides on its first example).
    Returns the manifest's ``val_depth`` entry: the number of examples, or why there are none.
    """
    for ref in read_split(out, "train"):
        ref.depth_path(out).unlink(missing_ok=True)
    by_folder = {stream.folder: stream for stream in streams}
    val = read_split(out, "val")
    frames = {ref: [_kitti_frame(path) for path in example_frames(by_folder[ref.folder], ref, settings.seq_length)]
              for ref in val}  # fmt: skip
    needed = {root / frame.date / "calib_velo_to_cam.txt" for pairs in frames.values() for root, frame in pairs}
    needed |= {frame.velodyne_path(root) for pairs in frames.values() for root, frame in pairs}
    missing = sorted(str(path) for path in needed if not path.is_file())
    if missing:
        return {"examples": 0, "reason": f"{len(missing)} velodyne file(s) missing, e.g. {missing[0]}"}
    for ref, pairs in frames.items():
        depths = []
        for root, frame in pairs:
            full = generate_depth_map(frame.calib_dir(root), frame.velodyne_path(root), frame.camera)
            # KITTI raw frames are fitted whole (no crops), as the images were.
            (view,) = make_views(*full.shape, settings.height, settings.width)
            depths.append(fit_sparse_depth(full, view, settings.height, settings.width))
        write_example_depth(out, ref, depths, (settings.height, settings.seq_length * settings.width))
    return {"examples": len(val), "source": "velodyne scans, Eigen projection (x forward, metres), 0 = no point"}
