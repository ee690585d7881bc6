"""Procedural scenes: a winding route, and the boxes, cylinders and spheres placed along it.

The scene's world frame has the camera axes of a level camera looking along the route's start:
x to the right, y down (gravity), z forward; the ground is the plane y = 0, so a point at height
h above the ground has y = -h. The route is the curve x = f(z) with f a sum of long sinusoids, so
it turns smoothly, never turns back, and its arclength and lateral offset are cheap to evaluate.
Lateral offsets are positive to the right of the direction of travel.

Two kinds of scene share this frame:
- "street": asphalt with lane marks, parking strips with parked cars, sidewalks with street lamps
  and trees, building facades (brick or plaster, with windows) at varying setbacks on both sides.
- "park": a gravel path through grass, trees of varying size near and far, bushes, rocks,
  benches and lamps: natural textures, irregular geometry and a different depth distribution.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from dataclasses import dataclass

import numpy as np

from vid2depth.data.synthetic.roads import RoadNetwork
from vid2depth.choices import SCENE_KINDS
from vid2depth.data.synthetic.textures import ValueNoise



class ShapeType(enum.IntEnum):
    BOX = 0
    CYLINDER = 1  # vertical, uncapped: the camera is always below the tops of poles and trunks
    SPHERE = 2


class Material(enum.IntEnum):
    BRICK = 0
    PLASTER = 1
    CAR_BODY = 2
    CAR_CABIN = 3
    METAL = 4
    BARK = 5
    FOLIAGE = 6
    ROCK = 7
    WOOD = 8
    VEHICLE_CABIN = 9  # a moving car's cabin: its glass is textured in the car's own frame


# Street cross-section (metres of lateral offset from the centre line).
LANE_EDGE = 3.5
PARKING_EDGE = 5.5
CURB_EDGE = 5.7
SIDEWALK_EDGE = 9.0
PARK_PATH_HALF_WIDTH = 1.4

# Where each motion travels, as a lateral offset from the route's centre line, per scene kind:
# a car keeps to the right lane, a bike to the right edge of the road.
TRAVEL_LATERAL: dict[str, dict[str, float]] = {
    "street": {"drive": 1.75, "handheld": 2.4, "bike": 2.4},
    "park": {"drive": 0.0, "handheld": 0.0, "bike": 0.0},
}


@dataclass(frozen=True)
class Route:
    """The route x = f(z), f(z) = sum_i a_i sin(k_i z + phi_i), with an arclength table."""

    amplitudes: np.ndarray
    wavenumbers: np.ndarray
    phases: np.ndarray
    z_table: np.ndarray
    s_table: np.ndarray
    x_table: np.ndarray
    slope_table: np.ndarray

    @staticmethod
    def random(rng: np.random.Generator, length: float, max_slope: float = 0.45) -> "Route":
        """A random route covering arclength [-50, length + 50] m; |f'| <= max_slope (~24 deg)."""
        wavelengths = rng.uniform(120.0, 450.0, size=3)
        wavenumbers = 2 * np.pi / wavelengths
        slopes = rng.dirichlet(np.ones(3)) * max_slope * rng.uniform(0.3, 1.0)
        amplitudes = slopes / wavenumbers
        phases = rng.uniform(0, 2 * np.pi, size=3)
        z_table = np.arange(-60.0, length + 60.0, 0.25)
        zeros = np.zeros_like(z_table)
        route = Route(amplitudes, wavenumbers, phases, z_table, zeros, zeros, zeros)
        slope = route.slope(z_table)
        speed = np.sqrt(1.0 + slope**2)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(z_table))])
        s -= np.interp(0.0, z_table, s)
        return Route(amplitudes, wavenumbers, phases, z_table, s, route.center_x(z_table), slope)

    def center_x(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        return np.sum(self.amplitudes * np.sin(z[..., None] * self.wavenumbers + self.phases), axis=-1)

    def slope(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        terms = self.amplitudes * self.wavenumbers * np.cos(z[..., None] * self.wavenumbers + self.phases)
        return np.sum(terms, axis=-1)

    def z_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(s, self.s_table, self.z_table)

    def frame_at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0):
        """Ground point (x, z) at arclength `s` shifted `lateral` m to the right, and the heading."""
        z0 = self.z_at(s)
        heading = np.arctan(self.slope(z0))
        x = self.center_x(z0) + lateral * np.cos(heading)
        z = z0 - lateral * np.sin(heading)
        return x, z, heading

    def lateral_and_arclength(self, x: np.ndarray, z: np.ndarray):
        """Lateral offset and arclength of the closest route point to ground points (x, z).

        Two Newton steps along the tangent from the point's own z; exact to ~2e-3 m for the
        curvatures used here within the 10 m of the route where markings are drawn. The route is
        read from its 0.25 m tables (linear interpolation errs by < 1e-4 m at these wavelengths).
        """
        x = np.asarray(x, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        z0 = z
        for _ in range(2):
            slope = np.interp(z0, self.z_table, self.slope_table)
            inv_norm = 1.0 / np.sqrt(1.0 + slope * slope)
            dx = x - np.interp(z0, self.z_table, self.x_table)
            dz = z - z0
            along = (dx * slope + dz) * inv_norm
            z0 = z0 + along * inv_norm
        slope = np.interp(z0, self.z_table, self.slope_table)
        inv_norm = 1.0 / np.sqrt(1.0 + slope * slope)
        dx = x - np.interp(z0, self.z_table, self.x_table)
        dz = z - z0
        lateral = (dx - dz * slope) * inv_norm
        along = (dx * slope + dz) * inv_norm
        return lateral, np.interp(z0, self.z_table, self.s_table) + along


@dataclass(frozen=True)
class Objects:
    """A table of N primitives, all with an oriented bounding box used for culling.

    `half` holds the box half-extents in the object's frame (x across, y up-down, z along the
    yaw direction); for a cylinder (radius, half height, radius), for a sphere (r, r, r).
    `params` are material parameters (see `materials.py`); `tag` is a per-object random number
    in [0, 1) for variation within a material.
    """

    shape: np.ndarray  # (N,) int8 ShapeType
    center: np.ndarray  # (N, 3) float64, world
    half: np.ndarray  # (N, 3) float32
    yaw: np.ndarray  # (N,) float64, rotation about the world y axis
    material: np.ndarray  # (N,) int8 Material
    color: np.ndarray  # (N, 3) float32 base albedo
    params: np.ndarray  # (N, 4) float32
    tag: np.ndarray  # (N,) float32

    def __len__(self) -> int:
        return len(self.shape)

    def take(self, index: np.ndarray) -> "Objects":
        """The objects at `index` (an index or boolean array), in that order."""
        return Objects(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

    @staticmethod
    def concatenate(first: "Objects", second: "Objects") -> "Objects":
        """`first`'s objects, then `second`'s (both sorted by shape, `first` all boxes, so the
        result stays sorted by shape as the renderer needs)."""
        return Objects(*(np.concatenate([getattr(first, f.name), getattr(second, f.name)])
                         for f in dataclasses.fields(first)))

    @functools.cached_property
    def yaw_cos_sin(self) -> tuple[np.ndarray, np.ndarray]:
        """cos and sin of every yaw, (N,) float32 each (computed once, used every frame)."""
        return np.cos(self.yaw).astype(np.float32), np.sin(self.yaw).astype(np.float32)

    @functools.cached_property
    def corners(self) -> np.ndarray:
        """The 8 corners of every bounding box, (N, 8, 3) world (computed once, used every frame)."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        local = signs[None] * self.half[:, None, :]  # (N, 8, 3)
        cos, sin = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = cos * local[..., 0] + sin * local[..., 2]
        z = -sin * local[..., 0] + cos * local[..., 2]
        return np.stack([x, local[..., 1], z], axis=-1) + self.center[:, None, :]


@dataclass(frozen=True)
class StreetLayout:
    """A street's cross-section and ground colours; the defaults are the demo's street.

    Offsets are metres from the centre line to where each band ends: the lanes of one direction
    (`lane_edge`), the parking strip, the curb and the sidewalk; the yards lie beyond. Colours are
    linear RGB albedos before the per-surface texture.
    """

    lane_edge: float = LANE_EDGE
    parking_edge: float = PARKING_EDGE
    curb_edge: float = CURB_EDGE
    sidewalk_edge: float = SIDEWALK_EDGE
    lane_width: float = LANE_EDGE
    """Width of one lane; lanes of one direction are parted by dashed lines every `lane_width`."""
    asphalt: tuple[float, float, float] = (0.26, 0.26, 0.27)
    marking: tuple[float, float, float] = (0.85, 0.85, 0.8)
    curb: tuple[float, float, float] = (0.7, 0.7, 0.68)
    sidewalk: tuple[float, float, float] = (0.62, 0.6, 0.57)
    yard: tuple[float, float, float] = (0.3, 0.38, 0.18)

    def __post_init__(self) -> None:
        edges = (0.0, self.lane_edge, self.parking_edge, self.curb_edge, self.sidewalk_edge)
        if any(b < a for a, b in zip(edges[:-1], edges[1:])) or not 0 < self.lane_width <= self.lane_edge:
            raise ValueError(f"street bands must widen outwards with 0 < lane_width <= lane_edge, got {self}")


@dataclass(frozen=True)
class Lighting:
    """Light of an evaluation world (`family.py`); a scene without one has the demo's light
    (`render.AMBIENT`, no haze, no shadows)."""

    ambient: float
    """Light on a vertical face in shadow; the sun adds up to 1 - ambient, the sky 0.15 more upwards."""
    haze: float = 0.0
    """Extinction coefficient of the air, 1/m: a surface d m away keeps exp(-haze d) of its colour
    and takes the rest from `haze_color`."""
    haze_color: tuple[float, float, float] = (0.8, 0.83, 0.87)
    shadows: bool = False
    """Whether objects shade the sun's light off the ground and off each other."""

    def __post_init__(self) -> None:
        if not 0 <= self.ambient <= 1 or not self.haze >= 0:
            raise ValueError(f"ambient must be in [0, 1] and haze >= 0, got {self.ambient} and {self.haze}")


@dataclass(frozen=True)
class Scene:
    kind: str
    route: Route | RoadNetwork
    """The camera's route: a `Route`, or a `RoadNetwork` (the evaluation worlds), which answers the
    same queries (`frame_at`, `lateral_and_arclength`, `s_table`)."""
    objects: Objects
    noise: ValueNoise
    ground_tint: np.ndarray
    """(3,) float32: a per-scene colour tint of the ground, so scenes differ in overall look."""
    sun: np.ndarray
    """(3,) unit vector towards the sun, world frame."""
    num_moving: int = 0
    """Objects [0, num_moving) are moving vehicles at this frame (see `Traffic.scene_at`)."""
    moving_kinds: tuple[int, ...] = ()
    """Per moving object, its vehicle's kind (an index into `VEHICLE_KINDS`); empty for a scene
    built without `Traffic`, whose moving objects have no kind."""
    layout: StreetLayout = StreetLayout()
    """The street's cross-section and ground colours (street scenes)."""
    lighting: Lighting | None = None
    """None is the demo's light."""


class _ObjectList:
    """Collects primitives row by row, then freezes them into an `Objects` table."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, shape, x, y, z, half, yaw, material, color, params=(0, 0, 0, 0), tag=0.0) -> None:
        self.rows.append((int(shape), (x, y, z), tuple(half), float(yaw), int(material), tuple(color),
                          tuple(params), float(tag)))

    def freeze(self) -> Objects:
        if not self.rows:
            empty3 = np.zeros((0, 3), np.float32)
            return Objects(np.zeros(0, np.int8), empty3.astype(np.float64), empty3, np.zeros(0), np.zeros(0, np.int8),
                           empty3, np.zeros((0, 4), np.float32), np.zeros(0, np.float32))
        # Sorted by shape, so the renderer's (object, ray) pairs come in one run per shape.
        cols = list(zip(*sorted(self.rows, key=lambda row: row[0])))
        return Objects(
            shape=np.array(cols[0], dtype=np.int8),
            center=np.array(cols[1], dtype=np.float64),
            half=np.array(cols[2], dtype=np.float32),
            yaw=np.array(cols[3], dtype=np.float64),
            material=np.array(cols[4], dtype=np.int8),
            color=np.array(cols[5], dtype=np.float32),
            params=np.array(cols[6], dtype=np.float32),
            tag=np.array(cols[7], dtype=np.float32),
        )


def _sun(rng: np.random.Generator) -> np.ndarray:
    elevation = rng.uniform(np.deg2rad(30), np.deg2rad(60))
    azimuth = rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth)])
    return sun / np.linalg.norm(sun)


CAR_COLORS = np.array([
    [0.85, 0.85, 0.85], [0.6, 0.62, 0.65], [0.1, 0.1, 0.12], [0.55, 0.08, 0.08], [0.12, 0.2, 0.5],
    [0.35, 0.36, 0.38], [0.75, 0.7, 0.55], [0.15, 0.35, 0.2],
], dtype=np.float32)
BRICK_COLORS = np.array([[0.55, 0.25, 0.18], [0.62, 0.38, 0.25], [0.7, 0.6, 0.45], [0.45, 0.2, 0.15]], dtype=np.float32)
PLASTER_COLORS = np.array([
    [0.85, 0.8, 0.7], [0.8, 0.75, 0.6], [0.7, 0.75, 0.78], [0.9, 0.88, 0.85], [0.78, 0.62, 0.5],
    [0.6, 0.65, 0.58],
], dtype=np.float32)


def _add_tree(objs: _ObjectList, rng, x, z, trunk_radius, trunk_height, crown_radius, crowns=1,
              foliage=(0.22, 0.4, 0.15)) -> None:
    objs.add(ShapeType.CYLINDER, x, -trunk_height / 2, z, (trunk_radius, trunk_height / 2, trunk_radius), 0.0,
             Material.BARK, (0.35, 0.25, 0.17) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
    green = np.array(foliage) * rng.uniform(0.75, 1.25, 3)
    for k in range(crowns):
        r = crown_radius * (1.0 if k == 0 else rng.uniform(0.6, 0.85))
        dx, dz = (0.0, 0.0) if k == 0 else rng.normal(0, 0.45 * crown_radius, 2)
        height = trunk_height + 0.6 * r + (0.0 if k == 0 else rng.uniform(-0.3, 0.5) * crown_radius)
        objs.add(ShapeType.SPHERE, x + dx, -height, z + dz, (r, r, r), 0.0, Material.FOLIAGE,
                 green * rng.uniform(0.9, 1.1, 3), tag=rng.random())


def make_street(rng: np.random.Generator, length: float) -> Scene:
    """A street scene whose route covers arclength [0, length] m with room to look ahead."""
    route = Route.random(rng, length + 200.0)
    objs = _ObjectList()
    s_end = length + 190.0
    for side in (-1.0, 1.0):
        s = -40.0 + rng.uniform(0, 10)
        while s < s_end:  # building facades
            if rng.random() < 0.2:
                s += rng.uniform(3.0, 12.0)  # an alley or a yard
            frontage = rng.uniform(8.0, 24.0)
            depth = rng.uniform(10.0, 18.0)
            height = rng.uniform(5.0, 22.0)
            setback = rng.uniform(0.0, 5.0) if rng.random() < 0.6 else 0.0
            x, z, heading = route.frame_at(s + frontage / 2, side * (SIDEWALK_EDGE + setback + depth / 2))
            brick = rng.random() < 0.5
            palette = BRICK_COLORS if brick else PLASTER_COLORS
            color = palette[rng.integers(len(palette))] * rng.uniform(0.9, 1.1, 3)
            bay = rng.uniform(2.2, 3.6)
            floor = rng.uniform(2.8, 3.4)
            params = (bay, floor, rng.uniform(0.35, 0.6), rng.uniform(0.4, 0.6))
            objs.add(ShapeType.BOX, x, -height / 2, z, (depth / 2, height / 2, frontage / 2), heading,
                     Material.BRICK if brick else Material.PLASTER, color, params, rng.random())
            s += frontage + rng.uniform(0.0, 1.5)
        s = -40.0 + rng.uniform(0, 6)
        while s < s_end:  # parked cars
            if rng.random() < 0.25:
                s += rng.uniform(8.0, 25.0)
            car_length = rng.uniform(3.9, 4.7)
            width = rng.uniform(1.7, 1.85)
            body = rng.uniform(0.85, 1.0)
            cabin = rng.uniform(0.45, 0.6)
            color = CAR_COLORS[rng.integers(len(CAR_COLORS))] * rng.uniform(0.9, 1.1, 3)
            x, z, heading = route.frame_at(s + car_length / 2, side * rng.uniform(4.4, 4.6))
            objs.add(ShapeType.BOX, x, -body / 2, z, (width / 2, body / 2, car_length / 2), heading,
                     Material.CAR_BODY, color, tag=rng.random())
            cabin_length = car_length * rng.uniform(0.5, 0.6)
            objs.add(ShapeType.BOX, x, -(body + cabin / 2), z,
                     (0.45 * width, cabin / 2, cabin_length / 2), heading, Material.CAR_CABIN, color,
                     (cabin_length, 0, 0, 0), rng.random())
            s += car_length + rng.uniform(0.8, 6.0)
        s = -40.0 + rng.uniform(0, 20)
        while s < s_end:  # street lamps
            x, z, _ = route.frame_at(s, side * 6.0)
            h = rng.uniform(6.0, 8.0)
            r = rng.uniform(0.1, 0.15)
            objs.add(ShapeType.CYLINDER, x, -h / 2, z, (r, h / 2, r), 0.0, Material.METAL,
                     (0.45, 0.46, 0.48) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
            s += rng.uniform(25.0, 40.0)
        s = -40.0 + rng.uniform(0, 10)
        while s < s_end:  # sidewalk trees
            if rng.random() < 0.55:
                x, z, _ = route.frame_at(s, side * rng.uniform(7.3, 7.8))
                _add_tree(objs, rng, x, z, rng.uniform(0.14, 0.22), rng.uniform(2.6, 3.4), rng.uniform(1.5, 2.3))
            s += rng.uniform(9.0, 18.0)
    return Scene("street", route, objs.freeze(), ValueNoise(rng), rng.uniform(0.9, 1.1, 3).astype(np.float32),
                 _sun(rng))


def make_park(rng: np.random.Generator, length: float) -> Scene:
    """A park scene whose path covers arclength [0, length] m with room to look ahead."""
    route = Route.random(rng, length + 200.0, max_slope=0.6)
    objs = _ObjectList()
    s_end = length + 190.0
    for side in (-1.0, 1.0):
        # Trees in three bands: near ones give strong parallax, the far ring bounds the depth.
        for lateral_range, spacing, trunk_r, crown_r in (
            ((3.5, 14.0), 9.0, (0.15, 0.3), (1.3, 2.6)),
            ((14.0, 38.0), 7.0, (0.2, 0.35), (2.0, 3.5)),
            ((38.0, 70.0), 5.0, (0.3, 0.5), (3.5, 6.0)),
        ):
            s = -40.0 + rng.uniform(0, spacing)
            while s < s_end:
                x, z, _ = route.frame_at(s, side * rng.uniform(*lateral_range))
                crown = rng.uniform(*crown_r)
                _add_tree(objs, rng, x, z, rng.uniform(*trunk_r), rng.uniform(1.8, 3.5) + 0.3 * crown, crown,
                          crowns=int(rng.integers(1, 4)))
                s += rng.uniform(0.5, 1.5) * spacing
        s = -40.0 + rng.uniform(0, 5)
        while s < s_end:  # bushes, partly sunk into the ground
            r = rng.uniform(0.4, 1.1)
            x, z, _ = route.frame_at(s, side * (PARK_PATH_HALF_WIDTH + r + rng.uniform(0.3, 8.0)))
            objs.add(ShapeType.SPHERE, x, 0.3 * r, z, (r, r, r), 0.0, Material.FOLIAGE,
                     np.array([0.18, 0.33, 0.12]) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
            s += rng.uniform(3.0, 9.0)
        s = -40.0 + rng.uniform(0, 10)
        while s < s_end:  # rocks
            size = rng.uniform(0.3, 1.0, 3)
            x, z, heading = route.frame_at(s, side * rng.uniform(2.2, 15.0))
            objs.add(ShapeType.BOX, x, -0.35 * size[1], z, size / 2, heading + rng.uniform(0, np.pi), Material.ROCK,
                     (0.5, 0.49, 0.46) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
            s += rng.uniform(6.0, 16.0)
        s = -40.0 + rng.uniform(0, 30)
        while s < s_end:  # benches and lamps along the path
            x, z, heading = route.frame_at(s, side * 2.3)
            objs.add(ShapeType.BOX, x, -0.25, z, (0.25, 0.25, 0.9), heading, Material.WOOD,
                     (0.45, 0.3, 0.18) * rng.uniform(0.85, 1.15, 3), tag=rng.random())
            x, z, _ = route.frame_at(s + rng.uniform(4.0, 8.0), side * 1.9)
            objs.add(ShapeType.CYLINDER, x, -2.0, z, (0.08, 2.0, 0.08), 0.0, Material.METAL,
                     (0.2, 0.22, 0.2) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
            s += rng.uniform(25.0, 60.0)
    return Scene("park", route, objs.freeze(), ValueNoise(rng), rng.uniform(0.9, 1.1, 3).astype(np.float32),
                 _sun(rng))


VEHICLE_KINDS: tuple[str, ...] = ("lead", "oncoming", "crossing")
"""Moving vehicles, assigned in turn: ahead in the camera's lane at its speed, in the other lane
towards it, and across the street."""
UNKNOWN_KIND: int = len(VEHICLE_KINDS)
"""The label of a moving object whose vehicle kind is not known (see `Renderer.render_with_labels`)."""
LEAD_SPEED_TOLERANCE = 0.03
"""A lead car's speed differs from the camera's by at most this fraction of the camera's mean step."""
CROSSING_REACH = 30.0
"""A crossing vehicle exists while within this lateral distance (m) of the centre line."""


@dataclass(frozen=True)
class Traffic:
    """Vehicles that move along or across a street's route, each a body box and a cabin box.

    Vehicle i at frame k stands on the ground at route arclength `arclength[i, k]` and lateral
    offset `lateral[i, k]`, its length along the route's heading plus `turn[i]` (0 ahead, pi
    oncoming, +-pi/2 crossing), and exists at frame k where `active[i, k]`.
    """

    kind: np.ndarray  # (M,) int index into VEHICLE_KINDS
    arclength: np.ndarray  # (M, F) float64
    lateral: np.ndarray  # (M, F) float64
    turn: np.ndarray  # (M,) float64
    active: np.ndarray  # (M, F) bool
    size: np.ndarray  # (M, 5) length, width, body height, cabin height, cabin length
    color: np.ndarray  # (M, 3) float32
    tag: np.ndarray  # (M, 2) float32, body and cabin

    def __len__(self) -> int:
        return len(self.kind)

    def objects_at(self, route: Route, frame: int) -> Objects:
        """The active vehicles' boxes at `frame`: a body then a cabin per vehicle, all boxes."""
        objs = _ObjectList()
        for i in np.nonzero(self.active[:, frame])[0]:
            x, z, heading = route.frame_at(self.arclength[i, frame], self.lateral[i, frame])
            length, width, body, cabin, cabin_length = self.size[i]
            yaw = float(heading) + self.turn[i]
            objs.add(ShapeType.BOX, float(x), -body / 2, float(z), (width / 2, body / 2, length / 2), yaw,
                     Material.CAR_BODY, self.color[i], tag=self.tag[i, 0])
            objs.add(ShapeType.BOX, float(x), -(body + cabin / 2), float(z),
                     (0.45 * width, cabin / 2, cabin_length / 2), yaw, Material.VEHICLE_CABIN, self.color[i],
                     (cabin_length, 0, 0, 0), self.tag[i, 1])
        return objs.freeze()

    def scene_at(self, scene: Scene, frame: int) -> Scene:
        """`scene` with the vehicles at `frame` as its first `num_moving` objects."""
        moving = self.objects_at(scene.route, frame)
        kinds = np.repeat(self.kind[self.active[:, frame]], 2)  # a body and a cabin per vehicle, as objects_at
        return dataclasses.replace(scene, objects=Objects.concatenate(moving, scene.objects), num_moving=len(moving),
                                   moving_kinds=tuple(int(k) for k in kinds))


def make_traffic(
    rng: np.random.Generator, scene: Scene, distances: np.ndarray, lane: float, count: int,
    oncoming_lane: float = -TRAVEL_LATERAL["street"]["drive"],
) -> tuple[Scene, Traffic]:
    """`count` moving vehicles on a street, for a camera at route arclengths `distances` (F,).

    Vehicles take the kinds of `VEHICLE_KINDS` in turn. Lead cars drive in the camera's lane
    (lateral offset `lane`) 8-14 m ahead, each further one 10-16 m behind the previous, at the
    camera's speed plus a slow oscillation of at most `LEAD_SPEED_TOLERANCE` of its mean step (so
    they stay ahead however long the sequence). Oncoming cars drive in `oncoming_lane` (the demo street's other lane) towards
    the camera at 0.7-1.1 times its mean speed, starting 15-80 m ahead. The street kind has no
    junctions, so a crossing vehicle gets one: it crosses at 0.6-1.0 times the camera's mean
    speed at an arclength 15-45 m ahead of the camera at a random frame, and every static object
    in its corridor (parked cars, trees, lamps, whole buildings) is removed, which opens a side
    street there.

    Returns the scene (without the cleared objects) and the traffic.
    """
    if scene.kind != "street":
        raise ValueError(f"moving vehicles drive on streets; scene kind {scene.kind!r} has no road")
    if count < 0:
        raise ValueError(f"the number of moving vehicles must be >= 0, got {count}")
    distances = np.asarray(distances, dtype=np.float64)
    frames = np.arange(len(distances))
    step = (distances[-1] - distances[0]) / max(len(distances) - 1, 1) or 1.0
    s_low, s_high = scene.route.s_table[0] + 10.0, scene.route.s_table[-1] - 10.0
    kind = np.arange(count) % len(VEHICLE_KINDS)
    arclength = np.empty((count, len(frames)))
    lateral = np.empty((count, len(frames)))
    turn = np.zeros(count)
    lead_gap = 0.0
    corridors = []
    for i, k in enumerate(kind):
        if VEHICLE_KINDS[k] == "lead":
            lead_gap += rng.uniform(8.0, 14.0) if lead_gap == 0.0 else rng.uniform(10.0, 16.0)
            amplitude = rng.uniform(0.5, 1.5)
            rate = LEAD_SPEED_TOLERANCE * step / amplitude  # so the oscillation's speed is at most the tolerance
            arclength[i] = distances + lead_gap + amplitude * np.sin(rate * frames + rng.uniform(0, 2 * np.pi))
            lateral[i] = lane
        elif VEHICLE_KINDS[k] == "oncoming":
            arclength[i] = distances[0] + rng.uniform(15.0, 80.0) - rng.uniform(0.7, 1.1) * step * frames
            lateral[i] = oncoming_lane
            turn[i] = np.pi
        else:
            meet = rng.integers(len(frames))
            arclength[i] = distances[meet] + rng.uniform(15.0, 45.0)
            direction = rng.choice([-1.0, 1.0])
            lateral[i] = direction * rng.uniform(0.6, 1.0) * step * (frames - meet)
            turn[i] = direction * np.pi / 2
            corridors.append(arclength[i, 0])
    active = (arclength > s_low) & (arclength < s_high) & (np.abs(lateral) < CROSSING_REACH)
    length = rng.uniform(3.9, 4.7, count)
    size = np.stack([length, rng.uniform(1.7, 1.85, count), rng.uniform(0.85, 1.0, count),
                     rng.uniform(0.45, 0.6, count), length * rng.uniform(0.5, 0.6, count)], axis=1)
    color = CAR_COLORS[rng.integers(len(CAR_COLORS), size=count)] * rng.uniform(0.9, 1.1, (count, 3))
    traffic = Traffic(kind, arclength, lateral, turn, active, size, color.astype(np.float32),
                      rng.random((count, 2)).astype(np.float32))
    objects = scene.objects
    if corridors and len(objects):
        radius = np.linalg.norm(objects.half, axis=1)
        side, along = scene.route.lateral_and_arclength(objects.center[:, 0], objects.center[:, 2])
        clear = 3.5 + radius  # half a car's length and a margin, beyond the object's extent
        blocked = np.zeros(len(objects), dtype=bool)
        for s in corridors:
            blocked |= (np.abs(along - s) < clear) & (np.abs(side) < CROSSING_REACH + radius)
        objects = objects.take(~blocked)
    return dataclasses.replace(scene, objects=objects), traffic


def make_scene(kind: str, rng: np.random.Generator, length: float) -> Scene:
    """A scene of `kind` ("street" or "park") for a camera path of `length` metres."""
    if kind == "street":
        return make_street(rng, length)
    if kind == "park":
        return make_park(rng, length)
    raise ValueError(f"unknown scene kind {kind!r}; expected one of {SCENE_KINDS}")
