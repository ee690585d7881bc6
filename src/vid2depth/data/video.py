"""Any video file (MP4, MOV, MKV, ...) or folder of images as training examples.

This is the paper's point that any video with camera motion will do: its bike videos were a
hand-held phone's, 30 fps sampled every 6th frame, with intrinsics from a guessed 50.9 degree
horizontal field of view (no distortion model) and three vertical crops of each frame.

- `--input` is a video file, a folder of videos (one stream each, folder = file stem), or a
  folder of images (one stream, frames sorted by name, folder = the folder's name).
- Videos are decoded with PyAV (FFmpeg); frames are taken `--every N` decoded frames or at
  `--fps F` by their timestamps. Frame ids are the decoded frame index, zero-padded.
  `--every auto` chooses N for each stream from the parallax measured on its first frames
  (`vid2depth.data.parallax`) and reports what it measured in the manifest.
- Intrinsics of the original frame come from `--intrinsics fx,fy,cx,cy`, a `--cam` file (9
  numbers), `--hfov` (principal point at the centre), or, for images, the EXIF 35 mm-equivalent
  focal length.
- Frames whose mean absolute difference to the last kept frame is below `static_threshold`
  (intensities in [0, 1]) are dropped: the camera did not move, and a static pair teaches
  nothing about depth.
- Rotation metadata of phone videos is not applied: frames are used as stored, and a rotated
  video is noted in the manifest.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av

from vid2depth.choices import IMAGE_SUFFIXES, VIDEO_SUFFIXES
from vid2depth.config import UNKNOWN_CAMERA_HFOV_DEG
from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    FrameItem,
    PrepareResult,
    PrepareSettings,
    Stream,
    make_K,
    prepare_streams,
    read_cam_file,
    subsample,
)

DEFAULT_STATIC_THRESHOLD = 0.01
"""Mean absolute frame difference (in [0, 1]) below which a frame counts as static."""


@dataclass
class VideoFrames:
    """Frames decoded from a video file, sub-sampled by count (`every`) or by time (`fps`)."""

    path: Path
    every: int = 1
    fps: float | None = None
    _decoded: int = 0

    def iterate(self) -> Iterator[FrameItem]:
        try:
            container = av.open(str(self.path))
        except Exception as error:  # FFmpeg reports unreadable files through many error types
            yield FrameItem("", str(self.path), error=f"cannot open video ({error})")
            return
        with container:
            if not container.streams.video:
                yield FrameItem("", str(self.path), error="the file has no video stream")
                return
            stream = container.streams.video[0]
            # Frame-level threads let FFmpeg decode on the other cores while this one resizes.
            stream.thread_type = "AUTO"
            rate = float(stream.average_rate) if stream.average_rate else None
            next_time: float | None = None
            index = -1
            untimed = False
            try:
                for frame in container.decode(stream):
                    index += 1
                    self._decoded = index + 1
                    if self.fps is None:
                        if index % self.every:
                            continue
                    else:
                        time = frame.time if frame.time is not None else (index / rate if rate else None)
                        if time is None:
                            untimed = True
                            break
                        if next_time is not None and time < next_time - 1e-6:
                            continue
                        next_time = time if next_time is None else next_time
                        while next_time <= time + 1e-6:
                            next_time += 1.0 / self.fps
                    yield FrameItem(f"{index:010d}", f"{self.path}#{index}", image=frame.to_ndarray(format="rgb24"))
            except Exception as error:  # a truncated or corrupt stream: keep what decoded
                yield FrameItem("", str(self.path), error=f"decoding stopped after {index + 1} frame(s) ({error})")
                return
            if untimed:
                raise ValueError(f"{self.path}: frames carry no timestamps; use --every instead of --fps")

    @property
    def decoded(self) -> int:
        return self._decoded

    @property
    def estimated_frames(self) -> int | None:
        """Frames the sub-sampling will yield, from the container's frame count (None if unknown)."""
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                count, rate = stream.frames, stream.average_rate
        except Exception:  # an unreadable file is reported when it is decoded
            return None
        if not count:
            return None
        if self.fps is not None and rate:
            return max(1, round(count * self.fps / float(rate)))
        return -(-count // self.every)


def video_rotation(path: Path) -> int:
    """Rotation (degrees) in the first frame's display matrix, 0 when none or unreadable."""
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                return int(getattr(frame, "rotation", 0) or 0)
    except Exception:  # an unreadable file is reported by the stream itself
        return 0
    return 0


def camera_spec(intrinsics: tuple[float, float, float, float] | None = None, cam_file: Path | None = None,
                hfov_deg: float | None = None, allow_exif: bool = False, unknown: bool = False) -> CameraSpec:
    """The `CameraSpec` of the one given option, else EXIF (images only).

    `unknown` (`--unknown-intrinsics`): nobody knows the camera; examples get the nominal
    intrinsics of `UNKNOWN_CAMERA_HFOV_DEG`, marked unknown, for `train --learn-intrinsics`.
    """
    options = (("--intrinsics", intrinsics), ("--cam", cam_file), ("--hfov", hfov_deg),
               ("--unknown-intrinsics", unknown or None))
    given = [name for name, v in options if v is not None]
    if len(given) > 1:
        raise ValueError(f"give only one of --intrinsics, --cam, --hfov, --unknown-intrinsics (got {', '.join(given)})")
    if unknown:
        return CameraSpec(hfov_deg=UNKNOWN_CAMERA_HFOV_DEG, known=False,
                          source=f"unknown (nominal {UNKNOWN_CAMERA_HFOV_DEG:g} degree field of view)")
    if intrinsics is not None:
        fx, fy, cx, cy = intrinsics
        return CameraSpec.fixed(make_K(fx, fy, cx, cy), f"--intrinsics {fx},{fy},{cx},{cy}")
    if cam_file is not None:
        return CameraSpec.fixed(read_cam_file(cam_file), str(cam_file))
    if hfov_deg is not None:
        if not 0 < hfov_deg < 180:
            raise ValueError(f"--hfov must be in (0, 180) degrees, got {hfov_deg}")
        return CameraSpec(hfov_deg=hfov_deg, source=f"--hfov {hfov_deg}")
    if allow_exif:
        return CameraSpec(exif=True, source="EXIF")
    raise ValueError("videos carry no focal length: give --hfov DEG, --cam FILE or --intrinsics fx,fy,cx,cy "
                     "(or --unknown-intrinsics to learn them in training)")


def _files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


def video_streams(path: Path, camera: CameraSpec, every: int = 1, fps: float | None = None,
                  crops: str = "none", static_threshold: float = DEFAULT_STATIC_THRESHOLD) -> list[Stream]:
    """The streams of a video file, a folder of videos, or a folder of images."""
    path = Path(path)
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    if fps is not None and not fps > 0:
        raise ValueError(f"--fps must be > 0, got {fps}")
    if fps is not None and every != 1:
        raise ValueError(f"give --every or --fps, not both (got --every {every} --fps {fps})")
    if static_threshold < 0:
        raise ValueError(f"--static-threshold must be >= 0, got {static_threshold}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: input does not exist")

    def video(file: Path) -> Stream:
        return Stream(file.stem, str(file), VideoFrames(file, every, fps), camera, crops, 0.0, static_threshold)

    no_focal = "videos carry no focal length: give --hfov DEG, --cam FILE or --intrinsics fx,fy,cx,cy"
    if path.is_file():
        if camera.exif:
            raise ValueError(f"{path}: {no_focal}")
        return [video(path)]
    videos, images = _files(path, VIDEO_SUFFIXES), _files(path, IMAGE_SUFFIXES)
    if videos and images:
        raise ValueError(f"{path}: holds both videos and images; point --input at a folder of one kind")
    if videos:
        if camera.exif:
            raise ValueError(f"{path}: {no_focal}")
        return [video(v) for v in videos]
    if not images:
        raise ValueError(f"{path}: no video files ({', '.join(VIDEO_SUFFIXES)}) or images found")
    if fps is not None:
        raise ValueError(f"{path}: --fps needs timestamps, which image folders lack; use --every")
    kept = subsample(images, every)
    frames = FileFrames(kept, [p.stem for p in kept])
    return [Stream(path.resolve().name, str(path), frames, camera, crops, 0.0, static_threshold)]


def auto_every(stream: Stream) -> tuple[Stream, dict]:
    """`stream` sampled at the stride its measured parallax asks for (`vid2depth.data.parallax`).

    `stream` must take every frame. Returns the strided stream and what was measured: the chosen
    `every`, the median parallax and turn of each stride in pixels at the analysis width, that
    width, the target, and whether the video looks hand-held at the chosen stride
    (`looks_hand_held`; `prepare_video` then adds `hand_held_note` to the manifest's notes).

    Raises:
        ValueError: naming the input, when no pair of its first frames could be matched.
    """
    from vid2depth.data.parallax import ANALYSED_FRAMES, TARGET_PARALLAX, choose_every, looks_hand_held, measure_motion

    images = []
    for item in stream.frames.iterate():
        if item.image is not None:
            images.append(item.image)
        if len(images) == ANALYSED_FRAMES:
            break
    if len(images) < 2:
        raise ValueError(f"{stream.input}: --every auto needs at least 2 readable frames, found {len(images)}")
    height, width = images[0].shape[:2]
    first = str(stream.frames.paths[0]) if isinstance(stream.frames, FileFrames) else stream.input  # EXIF's source
    parallax, turn, analysis_width = measure_motion(images, stream.camera.resolve(height, width, first))
    try:
        every = choose_every(parallax, analysis_width)
    except ValueError as error:
        raise ValueError(f"{stream.input}: --every auto: {error}; give --every N") from None
    frames = stream.frames
    if isinstance(frames, VideoFrames):
        frames = VideoFrames(frames.path, every)
    else:
        frames = FileFrames(subsample(frames.paths, every), subsample(frames.frame_ids, every))
    report = {"every": every, "parallax_px": {str(k): round(v, 3) for k, v in parallax.items()},
              "turn_px": {str(k): round(v, 3) for k, v in turn.items()},
              "analysis_width": analysis_width, "target_px": round(TARGET_PARALLAX * analysis_width, 3),
              "hand_held": looks_hand_held(parallax, turn, every)}
    return dataclasses.replace(stream, frames=frames), report


def hand_held_note(name: str, every: int, turn_px: float, parallax_px: float) -> str:
    """The manifest's note (and `prepare video`'s line) for a stream that `looks_hand_held`."""
    return (f"{name}: at --every {every} the camera's turn moves the image {turn_px:.1f} px between frames, against "
            f"{parallax_px:.1f} px of parallax: a hand-held video. Train with --hand-held "
            f"(docs/findings.md); on the synthetic bike ride a longer stride (--every 6) learned better than --every auto's")


def prepare_video(path: Path, out: Path, settings: PrepareSettings, camera: CameraSpec, every: int | str = 1,
                  fps: float | None = None, crops: str = "none",
                  static_threshold: float = DEFAULT_STATIC_THRESHOLD) -> PrepareResult:
    """Prepare a video file, a folder of videos or a folder of images into the training format.

    `every` is a frame stride or "auto" (each stream's from its measured parallax, see `auto_every`).
    """
    if every == "auto" and fps is not None:
        raise ValueError(f"give --every or --fps, not both (got --every auto --fps {fps})")
    streams = video_streams(path, camera, 1 if every == "auto" else every, fps, crops, static_threshold)
    extra: dict = {}
    if every == "auto":
        measured = [auto_every(stream) for stream in streams]
        streams = [stream for stream, _ in measured]
        extra["every_auto"] = {stream.folder: report for stream, report in measured}
    rotated = {
        s.input: video_rotation(Path(s.input)) for s in streams if isinstance(s.frames, VideoFrames)
    }
    notes = [f"{name}: rotation metadata of {deg} degrees not applied" for name, deg in rotated.items() if deg]
    for stream, report in measured if every == "auto" else ():
        if report["hand_held"]:
            k = str(report["every"])
            notes.append(hand_held_note(stream.input, report["every"], report["turn_px"][k], report["parallax_px"][k]))
    return prepare_streams(
        streams, out, settings, "video", path,
        source_settings={"every": every, "fps": fps, "crops": crops, "static_threshold": static_threshold,
                         "intrinsics": camera.source},
        extra={"notes": notes, **extra, **({} if camera.known else {"intrinsics_known": False})},
    )

