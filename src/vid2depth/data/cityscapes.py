"""Cityscapes video snippets (`leftImg8bit_sequence`) as training examples.

Layout (the Cityscapes packages `leftImg8bit_sequence_trainvaltest` and `camera_trainvaltest`):

    ROOT/leftImg8bit_sequence/train/aachen/aachen_000000_000000_leftImg8bit.png ...
    ROOT/camera/train/aachen/aachen_000000_000019_camera.json

File names are `{city}_{seq:06d}_{frame:06d}_leftImg8bit.png`; each snippet is 30 consecutive
frames around an annotated one. The camera JSON holds `{"extrinsic": {...}, "intrinsic":
{"fx", "fy", "u0", "v0"}}`; one camera serves a whole city, so a snippet takes the JSON of its
own sequence where there is one, else any of its city's. As in the release, the bottom 25% of
each frame (the car's hood) is cropped and every 2nd frame is used. Each run of consecutive
frame numbers is one stream, folder `{city}_{seq}`.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    PrepareResult,
    PrepareSettings,
    Stream,
    make_K,
    prepare_streams,
    subsample,
)

FRAME_PATTERN = re.compile(r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_leftImg8bit\.png$")
HOOD_FRACTION = 0.25
"""Share of the rows cropped at the bottom (the car's hood)."""


def read_camera_json(path: Path) -> np.ndarray:
    """3x3 intrinsics from a Cityscapes camera JSON (`intrinsic.fx, fy, u0, v0`)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        intrinsic = data["intrinsic"]
        fx, fy, u0, v0 = (float(intrinsic[k]) for k in ("fx", "fy", "u0", "v0"))
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: camera JSON is missing") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path}: not a Cityscapes camera JSON with intrinsic fx, fy, u0, v0 ({error!r})") from None
    return make_K(fx, fy, u0, v0)


def _camera_file(camera_dir: Path, city: str, seq: str) -> Path:
    own = sorted(camera_dir.glob(f"{city}_{seq}_*_camera.json"))
    if own:
        return own[0]
    any_in_city = sorted(camera_dir.glob(f"{city}_*_camera.json"))
    if any_in_city:
        return any_in_city[0]
    raise FileNotFoundError(f"{camera_dir}: no camera JSON for city {city!r} (expected {city}_{seq}_*_camera.json)")


def _consecutive_runs(frames: list[tuple[int, Path]]) -> list[list[tuple[int, Path]]]:
    runs: list[list[tuple[int, Path]]] = []
    for number, path in frames:
        if runs and number == runs[-1][-1][0] + 1:
            runs[-1].append((number, path))
        else:
            runs.append([(number, path)])
    return runs


def cityscapes_streams(root: Path, splits: Sequence[str] = ("train",), every: int = 2,
                       crop_bottom: float = HOOD_FRACTION) -> list[Stream]:
    """One stream per run of consecutive frames of each snippet in `splits`."""
    root = Path(root)
    seq_root = root / "leftImg8bit_sequence"
    if not seq_root.is_dir():
        raise FileNotFoundError(f"{seq_root}: Cityscapes 'leftImg8bit_sequence' folder does not exist")
    streams: list[Stream] = []
    for split in splits:
        split_dir = seq_root / split
        if not split_dir.is_dir():
            raise FileNotFoundError(f"{split_dir}: split folder does not exist")
        for city_dir in sorted(p for p in split_dir.iterdir() if p.is_dir()):
            snippets: dict[tuple[str, str], list[tuple[int, Path]]] = defaultdict(list)
            for path in city_dir.glob("*_leftImg8bit.png"):
                match = FRAME_PATTERN.match(path.name)
                if match:
                    snippets[(match["city"], match["seq"])].append((int(match["frame"]), path))
            for (city, seq), frames in sorted(snippets.items()):
                camera_json = _camera_file(root / "camera" / split / city_dir.name, city, seq)
                K = read_camera_json(camera_json)
                runs = _consecutive_runs(sorted(frames))
                for run in runs:
                    paths = subsample([p for _, p in run], every)
                    folder = f"{city}_{seq}" if len(runs) == 1 else f"{city}_{seq}_{run[0][0]:06d}"
                    streams.append(Stream(
                        folder=folder,
                        input=str(run[0][1].parent / f"{city}_{seq}_*"),
                        frames=FileFrames(paths, [FRAME_PATTERN.match(p.name)["frame"] for p in paths]),
                        camera=CameraSpec.fixed(K, str(camera_json)),
                        crop_bottom=crop_bottom,
                    ))
    return streams


def prepare_cityscapes(root: Path, out: Path, settings: PrepareSettings, splits: Sequence[str] = ("train",),
                       every: int = 2, crop_bottom: float = HOOD_FRACTION) -> PrepareResult:
    """Prepare Cityscapes sequences under `root` into the training format at `out`."""
    streams = cityscapes_streams(root, splits, every, crop_bottom)
    return prepare_streams(
        streams, out, settings, "cityscapes", Path(root),
        source_settings={"every": every, "splits": list(splits), "crop_bottom": crop_bottom},
    )
