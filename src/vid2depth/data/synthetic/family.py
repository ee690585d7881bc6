"""A family of evaluation worlds: every world's camera, car, streets, light and imaging drawn from
wide ranges that no recipe was tuned on (docs/worlds.md).

    from vid2depth.data.synthetic.family import FamilySettings, family_settings, generate_family_dataset
    world = family_settings(7)                       # world 7 of the "eval" family
    generate_family_dataset("data/eval_007", FamilySettings(world, 128, 416), num_scenes=4, frames_per_scene=200)

The ranges are the one table of this module: each field of `CameraParams`, `DrivingParams`,
`StreetParams`, `LightParams` and `ImagingParams` names its range (`Span` or `Choice`) in its
metadata, and its docstring says what it is. `family_settings(seed)` draws every field from its
range, uniformly, each from its own random stream (keyed by the field's name), so adding a field
never changes the values another field draws. A world's parameters are the same for a seed on every
machine, and its values are written to `world.json` beside the dataset it renders.

A world's dataset has the layout of `vid2depth.data.synthetic.dataset` (training examples,
`sequences/<scene>` with exact depth and poses, `manifest.json`), so training, `vid2depth
evaluate` and `load_sequence` read it as they read the demo's. Its scenes (train_000, val_000,
test_000, ...) are different streets of the same world: one camera, one driver, one town's
style, one imaging chain.

What is exact: the poses are the camera's, `T_world_cam` of each frame at its instant (the middle
of its exposure), world = the first camera, as in the demo's world. The depth is the z-depth of the
rendered geometry seen by the ray through each *output* pixel's centre (traced at the output
resolution, with the output intrinsics), not a reduction of the finer render's depth: a pixel on a
silhouette has the depth of whichever surface its centre sees, while its colour averages the
finer render over the pixel (as the camera's optics and `prepare`'s area reduction would).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vid2depth.data.synthetic.dataset import Sequence, _check_seed, write_dataset
from vid2depth.data.synthetic.driving import MAX_SPEED, drive
from vid2depth.data.synthetic.imaging import (
    image_motion,
    jpeg_round_trip,
    motion_blur,
    reduce,
    sensor,
    supersampled_intrinsics,
)
from vid2depth.data.synthetic.render import Renderer
from vid2depth.data.synthetic.scene import make_traffic
from vid2depth.data.synthetic.streets import make_family_street
from vid2depth.choices import FAMILIES
from vid2depth.data.synthetic.trajectory import smooth_noise

FAMILY_FPS = 10.0
"""Frame rate of every family world (KITTI's), frames per second."""
WORLD_FILE = "world.json"
_FAMILY_ENTROPY = 0x5EED_F00D
"""Mixed into every family seed, so world S of a family shares no random stream with the demo's seed S."""


@dataclass(frozen=True)
class Span:
    """A closed interval [low, high] drawn uniformly (as an integer where `integer`)."""

    low: float
    high: float
    integer: bool = False

    def draw(self, rng: np.random.Generator) -> float | int:
        if self.integer:
            return int(rng.integers(int(self.low), int(self.high) + 1))
        return float(rng.uniform(self.low, self.high))

    def contains(self, value: Any) -> bool:
        if self.integer and not isinstance(value, (int, np.integer)):
            return False
        return isinstance(value, (int, float, np.integer, np.floating)) and self.low <= value <= self.high

    def describe(self) -> str:
        return f"{self.low:g} to {self.high:g}" + (" (integer)" if self.integer else "")


@dataclass(frozen=True)
class Choice:
    """One of `options`, each as likely."""

    options: tuple

    def draw(self, rng: np.random.Generator) -> Any:
        return self.options[int(rng.integers(len(self.options)))]

    def contains(self, value: Any) -> bool:
        return any(value == option and type(value) is type(option) for option in self.options)

    def describe(self) -> str:
        return "one of " + ", ".join(str(option) for option in self.options)


def _span(low: float, high: float, integer: bool = False):
    return field(metadata={"range": Span(low, high, integer)})


def _choice(*options):
    return field(metadata={"range": Choice(tuple(options))})


def _check(params: Any) -> None:
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if not f.metadata["range"].contains(value):
            raise ValueError(f"{type(params).__name__}.{f.name} = {value!r} is outside its range "
                             f"({f.metadata['range'].describe()})")


@dataclass(frozen=True)
class CameraParams:
    """The camera and how it is mounted on the car."""

    hfov_deg: float = _span(40.0, 90.0)
    """Horizontal field of view, degrees (fx = fy = (W / 2) / tan(hfov / 2))."""
    principal_x: float = _span(-0.06, 0.06)
    """Principal point's offset from the image centre, fraction of the width (positive right)."""
    principal_y: float = _span(-0.1, 0.1)
    """Principal point's offset from the image centre, fraction of the height (positive down)."""
    height: float = _span(1.2, 2.2)
    """Height of the camera above the ground with the car at rest, metres."""
    forward: float = _span(0.0, 1.5)
    """How far the camera sits ahead of the body's pitch centre, metres."""
    pitch_deg: float = _span(-6.0, 4.0)
    """Pitch of the camera on the body, degrees (positive looks up)."""
    yaw_deg: float = _span(-2.0, 2.0)
    """Yaw of the camera off the car's axis, degrees (positive looks right)."""
    roll_deg: float = _span(-1.5, 1.5)
    """Roll of the camera on the body, degrees (positive lowers its right side)."""

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class DrivingParams:
    """The driver's speed, stops and lanes, and the car's body on its suspension."""

    cruise_speed: float = _span(3.0, 14.0)
    """Speed the driver keeps on a straight, m/s (never above `driving.MAX_SPEED`, 14 m/s)."""
    speed_variation: float = _span(0.0, 0.35)
    """Relative standard deviation of the wanted speed, which changes over ~100 m (clipped to 0.4-1.6x)."""
    acceleration: float = _span(0.8, 3.0)
    """Strongest acceleration, m/s^2."""
    deceleration: float = _span(1.5, 4.0)
    """Strongest braking, m/s^2."""
    lateral_acceleration: float = _span(1.5, 3.5)
    """Strongest lateral acceleration in a bend or a turn, m/s^2: the speed there is sqrt(it x radius)."""
    stops_per_km: float = _span(0.0, 5.0)
    """Stops in traffic, anywhere, per km (a Poisson process along the path)."""
    junction_stop_probability: float = _span(0.0, 1.0)
    """Probability of stopping before a junction (3 m before its square)."""
    stop_seconds: float = _span(0.5, 6.0)
    """Mean wait at a stop, seconds (each stop waits 0.5-1.5 times it)."""
    lane_changes_per_km: float = _span(0.0, 8.0)
    """Lane changes per km (a Poisson process; none within 30 m before and 60 m after a junction).
    On a street with one lane a way, each is a swerve of 0.6-1.2 m to the left and back."""
    lane_change_seconds: float = _span(2.5, 6.0)
    """Duration of a lane change, seconds (at the speed where it starts, at least 8 m)."""
    lane_wander: float = _span(0.0, 0.3)
    """Standard deviation of the slow lateral wander about the lane's centre, metres (over ~30 m)."""
    pitch_per_acceleration_deg: float = _span(0.1, 0.6)
    """Body pitch per m/s^2 of acceleration (nose up accelerating, down braking), degrees."""
    roll_per_acceleration_deg: float = _span(0.2, 0.9)
    """Body roll per m/s^2 of lateral acceleration (outwards in a bend), degrees."""
    suspension_hz: float = _span(1.0, 2.5)
    """Natural frequency of the body on its springs, Hz."""
    suspension_damping: float = _span(0.2, 0.7)
    """Damping ratio of the suspension (1 is critical)."""
    road_roughness: float = _span(0.0, 0.02)
    """Standard deviation of the road's height under each wheel track, metres (bounce, pitch, roll)."""
    roughness_length: float = _span(1.0, 8.0)
    """Correlation length of the road's unevenness, metres."""
    vibration_deg: float = _span(0.0, 0.1)
    """Standard deviation of the camera's independent per-frame shake on each axis, degrees."""

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class StreetParams:
    """The town: its street network, cross-section, buildings, vegetation and colours."""

    block_length: float = _span(40.0, 160.0)
    """Mean length of a straight between two events (a junction or a bend), metres (at least 15)."""
    junction_probability: float = _span(0.2, 0.8)
    """Probability that an event is a junction (side streets meet the path) rather than a bend."""
    turn_probability: float = _span(0.3, 0.9)
    """Probability that the path turns by 90 degrees at a junction rather than crossing it."""
    turn_radius: float = _span(8.0, 16.0)
    """Centre-line radius of a 90-degree turn at a junction, metres."""
    min_bend_radius: float = _span(30.0, 120.0)
    """Smallest radius of a bend (of 15-90 degrees), metres; each bend's is 1-3 times it."""
    side_street_length: float = _span(60.0, 140.0)
    """Length of each side street from its junction, metres."""
    lane_width: float = _span(2.7, 3.8)
    """Width of a lane, metres."""
    lanes_per_direction: int = _choice(1, 2)
    """Lanes each way."""
    parking_lane: bool = _choice(True, False)
    """Whether a parking strip (2.0-2.5 m, with parked cars) lines the lanes."""
    parking_width: float = _span(2.0, 2.5)
    """Width of the parking strip where there is one, metres."""
    parked_car_density: float = _span(0.2, 1.0)
    """Fraction of the parking strip's length taken by cars."""
    sidewalk_width: float = _span(1.5, 5.0)
    """Width of the sidewalk, metres."""
    building_height: float = _span(4.0, 25.0)
    """Typical building height, metres (each is 0.5-1.5 times it)."""
    building_frontage: float = _span(6.0, 24.0)
    """Typical width of a building along the street, metres (each is 0.5-1.5 times it)."""
    building_depth: float = _span(8.0, 20.0)
    """Typical depth of a building, metres (each is 0.7-1.3 times it)."""
    setback_probability: float = _span(0.0, 1.0)
    """Probability that a building stands back from the sidewalk behind a front yard."""
    setback_max: float = _span(1.0, 12.0)
    """Largest setback, metres (each set-back building's is uniform up to it)."""
    gap_probability: float = _span(0.05, 0.5)
    """Probability of a gap (an alley or a yard, 3-15 m) before each building."""
    brick_fraction: float = _span(0.0, 1.0)
    """Fraction of brick facades (the others are plaster)."""
    facade_brightness: float = _span(0.7, 1.2)
    """Brightness of the facades' palette, times the demo's."""
    palette_warmth: float = _span(-0.15, 0.15)
    """Shift of every facade colour towards red (positive) or blue (negative)."""
    asphalt_brightness: float = _span(0.6, 1.5)
    """Brightness of the asphalt, times the demo's."""
    sidewalk_brightness: float = _span(0.75, 1.25)
    """Brightness of curbs and sidewalks, times the demo's."""
    yard_greenness: float = _span(0.0, 1.0)
    """Colour of the yards and verges: 0 dry earth, 1 the demo's green grass."""
    street_tree_density: float = _span(0.0, 1.0)
    """Probability of a tree at each 8-16 m of sidewalk."""
    yard_vegetation: float = _span(0.0, 1.0)
    """Density of trees, bushes and hedges in front yards and gaps (0 none)."""
    tree_size: float = _span(0.7, 1.5)
    """Size of the trees, times the demo's sidewalk trees."""
    foliage_autumn: float = _span(0.0, 0.8)
    """Colour of the foliage: 0 summer green, towards 1 autumn yellow and orange."""
    lamp_spacing: float = _span(20.0, 60.0)
    """Typical distance between street lamps, metres (each gap is 0.8-1.2 times it)."""

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class LightParams:
    """The sun, the sky's light and the air."""

    sun_elevation_deg: float = _span(15.0, 70.0)
    """Elevation of the sun above the horizon, degrees."""
    sun_azimuth_deg: float = _span(0.0, 360.0)
    """Direction of the sun, degrees clockwise from the path's initial heading."""
    ambient: float = _span(0.2, 0.6)
    """Light on a face in shadow (the sun adds up to 1 - ambient): low is a clear day with hard
    shadows, high an overcast one."""
    haze: float = _span(0.0, 0.012)
    """Extinction coefficient of the air, 1/m (0.012 leaves 30 % of a surface's colour at 100 m)."""

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True)
class ImagingParams:
    """What the camera and the pipeline after it do to the picture."""

    render_factor: int = _choice(2, 3, 4)
    """The world is rendered at this many times the output size, then reduced with `prepare`'s
    area (box) filter."""
    jpeg_quality: int = _span(60, 95, integer=True)
    """JPEG quality every output frame goes through (then stored losslessly, in the layout's PNGs)."""
    exposure_bias: float = _span(-0.4, 0.3)
    """Log of the mean exposure gain (negative is darker)."""
    exposure_jitter: float = _span(0.0, 0.15)
    """Standard deviation of the log exposure gain from frame to frame."""
    exposure_frames: float = _span(1.0, 10.0)
    """Correlation length of the exposure's changes, frames."""
    shutter_ms: float = _span(1.0, 12.0)
    """Exposure time, milliseconds: the motion blur along the image motion during it."""
    noise_std: float = _span(0.0, 4.0)
    """Standard deviation of the sensor noise at the rendering resolution, 8-bit levels (the
    reduction divides it by about `render_factor`)."""
    vignetting: float = _span(0.0, 0.35)
    """Darkening of the image's corners (gain 1 - vignetting r^2, r = 1 at a corner)."""
    white_balance_red: float = _span(0.9, 1.1)
    """Gain of the red channel (green's is 1)."""
    white_balance_blue: float = _span(0.9, 1.1)
    """Gain of the blue channel."""

    def __post_init__(self) -> None:
        _check(self)


GROUPS: dict[str, type] = {
    "camera": CameraParams,
    "driving": DrivingParams,
    "street": StreetParams,
    "light": LightParams,
    "imaging": ImagingParams,
}
"""The groups of a world's parameters, by their key in `WorldSettings` and world.json."""


@dataclass(frozen=True)
class WorldSettings:
    """One world of a family: its seed and every drawn parameter."""

    family: str
    seed: int
    camera: CameraParams
    driving: DrivingParams
    street: StreetParams
    light: LightParams
    imaging: ImagingParams

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"family must be one of {FAMILIES}, got {self.family!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    def to_dict(self) -> dict:
        return {"family": self.family, "seed": int(self.seed),
                **{name: dataclasses.asdict(getattr(self, name)) for name in GROUPS}}

    @staticmethod
    def from_dict(record: dict) -> "WorldSettings":
        """The world of a `to_dict` record (world.json); raises ValueError naming a bad field."""
        try:
            groups = {name: cls(**record[name]) for name, cls in GROUPS.items()}
            return WorldSettings(record["family"], record["seed"], **groups)
        except (KeyError, TypeError) as error:
            raise ValueError(f"not a world record: {error}") from None


def parameter_table() -> list[tuple[str, str, str]]:
    """(group.field, range, doc) of every drawn parameter, in the order of the groups (docs/worlds.md)."""
    rows = []
    for name, cls in GROUPS.items():
        docs = _field_docs(cls)
        for f in dataclasses.fields(cls):
            rows.append((f"{name}.{f.name}", f.metadata["range"].describe(), docs.get(f.name, "")))
    return rows


def _field_docs(cls: type) -> dict[str, str]:
    """The docstrings under a dataclass's fields, read from its source."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(following, ast.Expr) and isinstance(following.value,
                                                                                              ast.Constant):
            docs[node.target.id] = " ".join(str(following.value.value).split())
    return docs


def family_settings(seed: int, family: str = "eval") -> WorldSettings:
    """World `seed` of `family`: every parameter drawn from its range (module doc)."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    groups = {}
    for name, cls in GROUPS.items():
        values = {}
        for f in dataclasses.fields(cls):
            key = zlib.crc32(f"{family}.{name}.{f.name}".encode())
            rng = np.random.default_rng(np.random.SeedSequence([_FAMILY_ENTROPY, int(seed), key]))
            values[f.name] = f.metadata["range"].draw(rng)
        groups[name] = cls(**values)
    return WorldSettings(family, int(seed), **groups)


def read_world(path: Path) -> WorldSettings:
    """The world written in `path` (a world.json, or a dataset folder holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / WORLD_FILE
    return WorldSettings.from_dict(json.loads(path.read_text()))


def write_world(path: Path, world: WorldSettings) -> None:
    Path(path).write_text(json.dumps(world.to_dict(), indent=2) + "\n")


@dataclass(frozen=True)
class FamilySettings:
    """What a family world's sequences look like: the world, the output frame size and the traffic."""

    world: WorldSettings
    height: int = 128
    """Frame height, pixels (the world is rendered at `world.imaging.render_factor` times it)."""
    width: int = 416
    """Frame width, pixels."""
    moving_objects: int = 0
    """Moving vehicles per scene (`scene.make_traffic`: lead, oncoming and crossing cars); 0 is a static world."""

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError(f"frame size must be positive, got {self.height}x{self.width}")
        if not isinstance(self.moving_objects, (int, np.integer)) or self.moving_objects < 0:
            raise ValueError(f"moving objects must be a non-negative integer, got {self.moving_objects!r}")

    def intrinsics(self) -> np.ndarray:
        """K (3, 3) of the output frames: fx = fy = (W / 2) / tan(hfov / 2), the principal point
        off the image centre by the world's `principal_x` W and `principal_y` H."""
        camera = self.world.camera
        focal = (self.width / 2) / np.tan(np.deg2rad(camera.hfov_deg) / 2)
        cx = (self.width - 1) / 2 + camera.principal_x * self.width
        cy = (self.height - 1) / 2 + camera.principal_y * self.height
        return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def render_family_sequence(settings: FamilySettings, num_frames: int, seed: int | np.random.SeedSequence,
                           progress: Any = None) -> Sequence:
    """Render `num_frames` frames of a new street of `settings.world`; deterministic given `seed`.

    The poses are the camera's at each frame (world = the first camera); the depth is traced at
    the output resolution (module doc); the frames went through the imaging chain of `imaging.py`.
    """
    if num_frames < 1:
        raise ValueError(f"a sequence needs at least 1 frame, got {num_frames}")
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(_check_seed(seed))
    # Streams apart from the demo's (`render_sequence`) for the same seed sequence.
    scene_rng, motion_rng, traffic_rng, imaging_rng = (
        np.random.default_rng(np.random.SeedSequence([_FAMILY_ENTROPY, *np.atleast_1d(root.entropy)],
                                                     spawn_key=(*root.spawn_key, j))) for j in range(4))
    world = settings.world
    # One frame more at each end: the blur needs the motion through each rendered frame.
    frames_driven = num_frames + 2
    scene = make_family_street(scene_rng, world.street, world.light, MAX_SPEED * (frames_driven - 1) / FAMILY_FPS + 40)
    network, layout = scene.route, scene.layout
    car = drive(network.path, network.junctions, world.driving, world.camera, world.street.lanes_per_direction,
                world.street.lane_width, FAMILY_FPS, frames_driven, motion_rng)
    poses = car.T_world_cam
    traffic = None
    if settings.moving_objects:
        scene, traffic = make_traffic(traffic_rng, scene, car.distances[1:-1], float(car.lateral[1]),
                                      settings.moving_objects, oncoming_lane=-0.5 * layout.lane_width)
    imaging = world.imaging
    factor = imaging.render_factor
    K = settings.intrinsics()
    fine = Renderer(settings.height * factor, settings.width * factor, supersampled_intrinsics(K, factor))
    coarse = Renderer(settings.height, settings.width, K)
    gains = np.exp(imaging.exposure_bias + imaging.exposure_jitter * smooth_noise(imaging_rng, num_frames,
                                                                                  imaging.exposure_frames))
    white_balance = (imaging.white_balance_red, 1.0, imaging.white_balance_blue)
    shutter_fraction = imaging.shutter_ms / 1000.0 * FAMILY_FPS
    frames = np.empty((num_frames, settings.height, settings.width, 3), dtype=np.uint8)
    depths = np.empty((num_frames, settings.height, settings.width), dtype=np.float32)
    kinds = np.full((num_frames, settings.height, settings.width), -1, dtype=np.int8)
    for k in range(num_frames):
        frame_scene = scene if traffic is None else traffic.scene_at(scene, k)
        pose = poses[k + 1]
        image, fine_depth, _ = fine.render_with_labels(frame_scene, pose, exposure=float(gains[k]))
        motion = image_motion(fine_depth, fine.K, np.linalg.inv(poses[k]) @ pose, np.linalg.inv(poses[k + 2]) @ pose)
        image = sensor(motion_blur(image, motion, shutter_fraction), imaging.vignetting, white_balance,
                       imaging.noise_std, imaging_rng)
        frames[k] = jpeg_round_trip(reduce(image, settings.height, settings.width), imaging.jpeg_quality)
        depths[k], kinds[k] = coarse.depth_with_labels(frame_scene, pose)
        if progress is not None:
            progress.update(1)
    relative = np.linalg.inv(poses[1]) @ poses[1:-1]
    relative[0] = np.eye(4)  # exactly, rather than up to rounding
    if traffic is None:
        return Sequence(frames, depths, relative, K, FAMILY_FPS)
    return Sequence(frames, depths, relative, K, FAMILY_FPS, kinds != -1, kinds)


def generate_family_dataset(
    out: Path,
    settings: FamilySettings,
    num_scenes: int = 4,
    frames_per_scene: int = 100,
    num_val_scenes: int = 1,
    num_test_scenes: int = 1,
    write_videos: bool = False,
    overwrite: bool = False,
    image_format: str = "jpg",
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Render streets of `settings.world` and write them in the layout of `generate_dataset`,
    with the world's parameters in OUT/world.json; the scenes' seed is the world's. Returns the
    manifest (also in OUT/manifest.json, whose "synthetic" entry holds the world too).

    Re-running with the same arguments resumes; the output does not depend on `workers`.
    """
    world = settings.world
    record = {"family": world.family, "world_seed": world.seed, "height": settings.height, "width": settings.width,
              "hfov_deg": world.camera.hfov_deg, "moving_objects": settings.moving_objects, "world": world.to_dict()}
    manifest = write_dataset(
        out, record, settings.intrinsics(), functools.partial(render_family_sequence, settings),
        {"family": world.family, "world_seed": world.seed}, settings.height, settings.width, num_scenes=num_scenes,
        frames_per_scene=frames_per_scene, seed=world.seed, num_val_scenes=num_val_scenes,
        num_test_scenes=num_test_scenes, write_videos=write_videos, overwrite=overwrite, image_format=image_format,
        progress=progress, workers=workers,
    )
    write_world(Path(out) / WORLD_FILE, world)
    return manifest
