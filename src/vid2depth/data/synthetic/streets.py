"""The towns of the evaluation worlds: buildings, parked cars, lamps and vegetation along every
street of a `roads.RoadNetwork`, in the style a world draws (`family.StreetParams`).

Objects are placed along each street as the demo's `scene.make_street` places them along its
route, with the world's widths, sizes, densities and colours. Where streets meet or bend sharply,
an object placed for one street may stand on another (or, on the inside of a tight bend, on its
own): every object whose footprint comes closer to any centre line than its kind allows (a
building half a metre beyond the curb, a tree, a bush or a lamp the curb, a parked car the lanes'
edge) is left out, which opens the junctions and leaves squares on the inside of tight bends.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vid2depth.data.synthetic.roads import Road, RoadNetwork, random_network
from vid2depth.data.synthetic.scene import (
    BRICK_COLORS,
    CAR_COLORS,
    PLASTER_COLORS,
    Lighting,
    Material,
    Scene,
    ShapeType,
    StreetLayout,
    _add_tree,
    _ObjectList,
)
from vid2depth.data.synthetic.textures import ValueNoise

if TYPE_CHECKING:
    from vid2depth.data.synthetic.family import LightParams, StreetParams

CURB_WIDTH = 0.2
SUMMER_FOLIAGE = np.array([0.22, 0.4, 0.15])
AUTUMN_FOLIAGE = np.array([0.58, 0.4, 0.1])
DRY_YARD = np.array([0.42, 0.36, 0.26])
LOOK_BEHIND = 60.0
"""Metres of street behind the camera's start."""


def street_layout(params: StreetParams) -> StreetLayout:
    """The cross-section and ground colours of a world's streets."""
    lane_edge = params.lanes_per_direction * params.lane_width
    parking_edge = lane_edge + (params.parking_width if params.parking_lane else 0.0)
    demo = StreetLayout()
    yard = DRY_YARD + params.yard_greenness * (np.array(demo.yard) - DRY_YARD)
    return StreetLayout(
        lane_edge=lane_edge, parking_edge=parking_edge, curb_edge=parking_edge + CURB_WIDTH,
        sidewalk_edge=parking_edge + CURB_WIDTH + params.sidewalk_width, lane_width=params.lane_width,
        asphalt=_colour(np.array(demo.asphalt) * params.asphalt_brightness),
        curb=_colour(np.array(demo.curb) * params.sidewalk_brightness),
        sidewalk=_colour(np.array(demo.sidewalk) * params.sidewalk_brightness),
        yard=_colour(yard),
    )


def _colour(rgb: np.ndarray) -> tuple[float, float, float]:
    r, g, b = (float(c) for c in np.clip(rgb, 0.0, 1.0))
    return r, g, b


class _Placer:
    """Adds objects that keep clear of the network's centre lines (module doc)."""

    def __init__(self, network: RoadNetwork) -> None:
        self.network = network
        self.objects = _ObjectList()

    def fits(self, x: float, z: float, half_across: float, half_along: float, heading: float, clearance: float) -> bool:
        """Whether no centre line passes within `clearance` of the footprint: the rectangle of
        half-extents (across, along) at (x, z), its length along `heading`."""
        reach = np.hypot(half_across, half_along) + clearance
        points = self.network.centre_points_near(x, z, reach)
        if len(points) == 0:
            return True
        dx, dz = points[:, 0] - x, points[:, 1] - z
        across = dx * np.cos(heading) - dz * np.sin(heading)
        along = dx * np.sin(heading) + dz * np.cos(heading)
        return not np.any((np.abs(across) < half_across + clearance) & (np.abs(along) < half_along + clearance))

    def box(self, road: Road, s: float, lateral: float, half: tuple[float, float, float], material: int, color,
            clearance: float, params=(0, 0, 0, 0), tag: float = 0.0, turn: float = 0.0) -> bool:
        """A box standing on the ground at (s, lateral) of `road`, its length along the road
        (turned by `turn`), if it fits; returns whether it was added."""
        x, z, heading = road.frame_at(s, lateral)
        heading = float(heading) + turn
        if not self.fits(float(x), float(z), half[0], half[2], heading, clearance):
            return False
        self.objects.add(ShapeType.BOX, float(x), -half[1], float(z), half, heading, material, color, params, tag)
        return True


def make_family_street(rng: np.random.Generator, params: StreetParams, light: LightParams, length: float) -> Scene:
    """A town whose path covers arclength [0, length] m, with room to look ahead and behind."""
    network = random_network(rng, length + 250.0, params, behind=LOOK_BEHIND)
    layout = street_layout(params)
    placer = _Placer(network)
    warmth = np.array([1.0 + params.palette_warmth, 1.0, 1.0 - params.palette_warmth])
    bricks = np.clip(BRICK_COLORS * params.facade_brightness * warmth, 0.0, 1.0)
    plasters = np.clip(PLASTER_COLORS * params.facade_brightness * warmth, 0.0, 1.0)
    foliage = tuple(SUMMER_FOLIAGE + params.foliage_autumn * (AUTUMN_FOLIAGE - SUMMER_FOLIAGE))
    for road in network.roads:
        s_low = max(float(road.s_table[0]), -LOOK_BEHIND - 20.0)
        s_high = float(road.s_table[-1])
        for side in (-1.0, 1.0):
            _buildings(placer, rng, road, side, s_low, s_high, params, layout, bricks, plasters, foliage)
            if params.parking_lane:
                _parked_cars(placer, rng, road, side, s_low, s_high, params, layout)
            _sidewalk_furniture(placer, rng, road, side, s_low, s_high, params, layout, foliage)
    elevation, azimuth = np.deg2rad(light.sun_elevation_deg), np.deg2rad(light.sun_azimuth_deg)
    sun = np.array([np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), np.cos(elevation) * np.cos(azimuth)])
    lighting = Lighting(ambient=float(light.ambient), haze=float(light.haze), shadows=True)
    return Scene("street", network, placer.objects.freeze(), ValueNoise(rng),
                 rng.uniform(0.9, 1.1, 3).astype(np.float32), sun / np.linalg.norm(sun), layout=layout,
                 lighting=lighting)


def _buildings(placer: _Placer, rng, road: Road, side: float, s_low: float, s_high: float, params: StreetParams,
               layout: StreetLayout, bricks: np.ndarray, plasters: np.ndarray, foliage) -> None:
    """Facades along one side of `road`, with front yards, gaps and their vegetation."""
    s = s_low + rng.uniform(0.0, 10.0)
    while s < s_high:
        if rng.random() < params.gap_probability:
            gap = rng.uniform(3.0, 15.0)
            _yard_vegetation(placer, rng, road, side, s, s + gap, layout.sidewalk_edge + 1.0,
                             layout.sidewalk_edge + 15.0, params, layout, foliage)
            s += gap
        frontage = params.building_frontage * rng.uniform(0.5, 1.5)
        depth = params.building_depth * rng.uniform(0.7, 1.3)
        height = params.building_height * rng.uniform(0.5, 1.5)
        setback = rng.uniform(0.0, params.setback_max) if rng.random() < params.setback_probability else 0.0
        brick = rng.random() < params.brick_fraction
        palette = bricks if brick else plasters
        color = palette[rng.integers(len(palette))] * rng.uniform(0.9, 1.1, 3)
        windows = (rng.uniform(2.2, 3.6), rng.uniform(2.8, 3.4), rng.uniform(0.35, 0.6), rng.uniform(0.4, 0.6))
        lateral = side * (layout.sidewalk_edge + setback + depth / 2)
        placer.box(road, s + frontage / 2, lateral, (depth / 2, height / 2, frontage / 2),
                   Material.BRICK if brick else Material.PLASTER, color, layout.curb_edge + 0.5, windows, rng.random())
        if setback > 1.5:
            _yard_vegetation(placer, rng, road, side, s, s + frontage, layout.sidewalk_edge + 0.5,
                             layout.sidewalk_edge + setback - 0.3, params, layout, foliage)
        s += frontage + rng.uniform(0.0, 1.5)


def _yard_vegetation(placer: _Placer, rng, road: Road, side: float, s0: float, s1: float, lateral0: float,
                     lateral1: float, params: StreetParams, layout: StreetLayout, foliage) -> None:
    """Bushes, small trees and a hedge in the strip [s0, s1] x [lateral0, lateral1] beside `road`."""
    if lateral1 - lateral0 < 0.8 or params.yard_vegetation <= 0.0:
        return
    clearance = layout.curb_edge
    if rng.random() < 0.5 * params.yard_vegetation:  # a hedge along the sidewalk
        half_height = rng.uniform(0.3, 0.8)
        placer.box(road, 0.5 * (s0 + s1), side * (lateral0 + 0.4), (0.35, half_height, 0.5 * (s1 - s0) - 0.3),
                   Material.FOLIAGE, np.array(foliage) * rng.uniform(0.7, 1.0, 3), clearance, tag=rng.random())
    for _ in range(rng.poisson(params.yard_vegetation * (s1 - s0) / 4.0)):
        s, lateral = rng.uniform(s0, s1), side * rng.uniform(lateral0 + 0.5, max(lateral1, lateral0 + 0.6))
        x, z, _ = road.frame_at(s, lateral)
        if rng.random() < 0.3:
            crown = rng.uniform(1.0, 2.5) * params.tree_size
            if placer.fits(float(x), float(z), 0.3, 0.3, 0.0, clearance):
                _add_tree(placer.objects, rng, float(x), float(z), rng.uniform(0.12, 0.25), rng.uniform(1.5, 3.0),
                          crown, crowns=int(rng.integers(1, 3)), foliage=foliage)
        else:
            r = rng.uniform(0.4, 1.2)
            if placer.fits(float(x), float(z), r, r, 0.0, clearance):
                placer.objects.add(ShapeType.SPHERE, float(x), 0.3 * r, float(z), (r, r, r), 0.0, Material.FOLIAGE,
                                   np.array(foliage) * 0.85 * rng.uniform(0.8, 1.2, 3), tag=rng.random())


def _parked_cars(placer: _Placer, rng, road: Road, side: float, s_low: float, s_high: float, params: StreetParams,
                 layout: StreetLayout) -> None:
    centre = 0.5 * (layout.lane_edge + layout.parking_edge)
    s = s_low + rng.uniform(0.0, 6.0)
    while s < s_high:
        car_length = rng.uniform(3.9, 4.7)
        gap = car_length * (1.0 / params.parked_car_density - 1.0) * rng.uniform(0.5, 1.5) + rng.uniform(0.8, 2.0)
        width, body, cabin = rng.uniform(1.7, 1.85), rng.uniform(0.85, 1.0), rng.uniform(0.45, 0.6)
        color = CAR_COLORS[rng.integers(len(CAR_COLORS))] * rng.uniform(0.9, 1.1, 3)
        lateral = side * (centre + rng.uniform(-0.1, 0.1))
        cabin_length = car_length * rng.uniform(0.5, 0.6)
        if placer.box(road, s + car_length / 2, lateral, (width / 2, body / 2, car_length / 2), Material.CAR_BODY,
                      color, layout.lane_edge - 0.1, tag=rng.random()):
            x, z, heading = road.frame_at(s + car_length / 2, lateral)
            placer.objects.add(ShapeType.BOX, float(x), -(body + cabin / 2), float(z),
                               (0.45 * width, cabin / 2, cabin_length / 2), float(heading), Material.CAR_CABIN, color,
                               (cabin_length, 0, 0, 0), rng.random())
        s += car_length + gap


def _sidewalk_furniture(placer: _Placer, rng, road: Road, side: float, s_low: float, s_high: float,
                        params: StreetParams, layout: StreetLayout, foliage) -> None:
    """Street lamps at the curb and trees on the sidewalk."""
    clearance = layout.curb_edge
    s = s_low + rng.uniform(0.0, params.lamp_spacing)
    while s < s_high:
        x, z, _ = road.frame_at(s, side * (layout.curb_edge + 0.3))
        h, r = rng.uniform(6.0, 8.0), rng.uniform(0.1, 0.15)
        if placer.fits(float(x), float(z), r, r, 0.0, clearance):
            placer.objects.add(ShapeType.CYLINDER, float(x), -h / 2, float(z), (r, h / 2, r), 0.0, Material.METAL,
                               (0.45, 0.46, 0.48) * rng.uniform(0.8, 1.2, 3), tag=rng.random())
        s += params.lamp_spacing * rng.uniform(0.8, 1.2)
    s = s_low + rng.uniform(0.0, 10.0)
    while s < s_high:
        if rng.random() < params.street_tree_density:
            lateral = layout.curb_edge + (layout.sidewalk_edge - layout.curb_edge) * rng.uniform(0.4, 0.6)
            x, z, _ = road.frame_at(s, side * lateral)
            if placer.fits(float(x), float(z), 0.3, 0.3, 0.0, clearance):
                size = params.tree_size
                _add_tree(placer.objects, rng, float(x), float(z), rng.uniform(0.14, 0.22) * size,
                          rng.uniform(2.6, 3.4) * size, rng.uniform(1.5, 2.3) * size, foliage=foliage)
        s += rng.uniform(8.0, 16.0)
