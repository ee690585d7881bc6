"""Albedo of every surface (ground, sky, object materials) at ray hit points.

All inputs are flat arrays over the hit points of one material; colours are linear RGB in [0, 1].
Surface coordinates `u`, `v` are metres along a face (`v` is the height above the ground on
vertical faces), so patterns keep their size in the world whatever the distance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vid2depth.data.synthetic.roads import RoadNetwork
from vid2depth.data.synthetic.scene import PARK_PATH_HALF_WIDTH, Material, Scene
from vid2depth.data.synthetic.textures import band, mix, pulse

WINDOW_SILL = 0.9
BRICK_ROW = 0.085
BRICK_LENGTH = 0.26
MORTAR = 0.012
LANE_DASH_PERIOD = 9.0
LANE_DASH_LENGTH = 3.0
LINE_HALF_WIDTH = 0.075


@dataclass
class SurfaceHits:
    """Hit points on objects, flat over M points."""

    point: np.ndarray  # (M, 3) world
    axis: np.ndarray  # (M,) face axis of a box hit (0 x, 1 y = top/bottom, 2 z); -1 otherwise
    u: np.ndarray  # (M,) metres along the face
    v: np.ndarray  # (M,) metres, height above the ground on vertical faces
    footprint: np.ndarray  # (M,) metres seen by one pixel
    index: np.ndarray  # (M,) object index

    def take(self, sel: np.ndarray) -> "SurfaceHits":
        return SurfaceHits(*(getattr(self, f)[sel] for f in self.__dataclass_fields__))


def _pattern_offset(scene: Scene, hits: SurfaceHits) -> np.ndarray:
    """A per-object shift (M,) of noise coordinates, so objects of one material differ."""
    return np.float32(1000.0) * scene.objects.tag[hits.index]


def _rgb(*c) -> np.ndarray:
    return np.array(c, dtype=np.float32)


def sky_color(directions: np.ndarray, scene: Scene) -> np.ndarray:
    """Sky at infinity for world ray directions (M, 3): a gradient with clouds on a far plane.

    The clouds are a function of direction only, so, like the real sky, they do not move as the
    camera translates.
    """
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    elevation = np.clip(-d[:, 1], 0.0, 1.0)
    horizon, zenith = _rgb(0.82, 0.87, 0.93), _rgb(0.32, 0.5, 0.82)
    color = mix(horizon, zenith, np.sqrt(elevation))
    up = np.maximum(-d[:, 1], 0.05)
    clouds = scene.noise.fbm(d[:, 0] / up, d[:, 2] / up, 0.6, 4)
    cover = np.clip((clouds - 0.45) * 3.0, 0.0, 1.0) * np.clip(elevation * 6.0, 0.0, 1.0)
    return mix(color, _rgb(0.95, 0.95, 0.95), 0.85 * cover)


def _regions(side: np.ndarray, edges: list[float], footprint: np.ndarray, painters, out: np.ndarray) -> None:
    """Accumulate into `out` the colour of regions [edges[k], edges[k+1]) of `side`, box-filtered.

    Each painter (an index array -> colours function) runs only where its region has weight, and
    the filtered weights of adjacent regions sum to 1, so edges between regions are anti-aliased.
    """
    for low, high, paint in zip(edges[:-1], edges[1:], painters):
        weight = band(side, low, high, footprint)
        sel = np.nonzero(weight > 0)[0]
        if len(sel):
            out[sel] += weight[sel, None] * paint(sel)


def _street_ground(scene: Scene, x, z, footprint) -> np.ndarray:
    noise = scene.noise
    layout = scene.layout
    lateral, s = scene.route.lateral_and_arclength(x, z)
    side = np.abs(lateral)
    junctions = scene.route.junctions if isinstance(scene.route, RoadNetwork) else ()

    def road(i):
        fw = footprint[i]
        grain = noise.fbm(x[i], z[i], 6.0, 3, fw)
        patches = noise.fbm(x[i] + 100.0, z[i], 0.35, 2, fw)
        parking = band(side[i], layout.lane_edge, np.inf, fw)
        asphalt = _rgb(*layout.asphalt) * ((0.7 + 0.35 * grain + 0.5 * (patches - 0.5)) * (1.0 + 0.1 * parking))[:, None]
        dashes = pulse(s[i], LANE_DASH_PERIOD, LANE_DASH_LENGTH / LANE_DASH_PERIOD, fw)
        centre = band(lateral[i], -LINE_HALF_WIDTH, LINE_HALF_WIDTH, fw)
        centre = centre * dashes
        edge = band(side[i], layout.lane_edge - LINE_HALF_WIDTH, layout.lane_edge + LINE_HALF_WIDTH, fw)
        lines = np.maximum(centre, edge)
        if layout.lane_width < layout.lane_edge:  # dashed lines between the lanes of one direction
            half = 0.5 * layout.lane_width
            offset = np.abs(np.mod(side[i] + half, layout.lane_width) - half)  # from the nearest lane line
            between = band(offset, -LINE_HALF_WIDTH, LINE_HALF_WIDTH, fw)
            between = between * band(side[i], 0.5, layout.lane_edge - 0.5, fw)  # not the centre or edge line
            lines = np.maximum(lines, between * dashes)
        for junction in junctions:  # no lines across a junction's square
            distance = np.hypot(x[i] - junction.x, z[i] - junction.z)
            lines = lines * band(distance, layout.parking_edge, np.inf, fw)
        return mix(asphalt, _rgb(*layout.marking), lines)

    def curb(i):
        return _rgb(*layout.curb) * (0.85 + 0.3 * noise.fbm(x[i] - 50.0, z[i], 2.0, 3, footprint[i]))[:, None]

    def sidewalk(i):
        # Square paving slabs aligned with the street, 1 m, with dark joints and a shade each.
        fw = footprint[i]
        joints = 1.0 - pulse(s[i], 1.0, 0.96, fw) * pulse(side[i], 1.0, 0.96, fw)
        slab = noise.lattice(np.floor(s[i]).astype(np.int64), np.floor(side[i]).astype(np.int64) + 91)
        fade = np.clip(2.0 - 4.0 * fw, 0.0, 1.0)
        concrete = noise.fbm(x[i] - 50.0, z[i], 2.0, 2, fw)
        shade = (1.0 + fade * 0.3 * (slab - 0.5)) * (0.8 + 0.35 * concrete) - 0.25 * joints
        return _rgb(*layout.sidewalk) * shade[:, None]

    def yard(i):
        return _rgb(*layout.yard) * (0.6 + 0.8 * noise.fbm(x[i], z[i] + 70.0, 1.5, 3, footprint[i]))[:, None]

    color = np.zeros((len(x), 3), dtype=np.float32)
    _regions(side, [-np.inf, layout.parking_edge, layout.curb_edge, layout.sidewalk_edge, np.inf], footprint,
             [road, curb, sidewalk, yard], color)
    return color


def _park_ground(scene: Scene, x, z, footprint) -> np.ndarray:
    noise = scene.noise
    lateral, _ = scene.route.lateral_and_arclength(x, z)
    # The path's edge wanders by up to 0.2 m, a function of the ground position like the rest.
    edge_distance = np.abs(lateral) - (PARK_PATH_HALF_WIDTH + 0.4 * (noise.fbm(x, z, 0.8, 2) - 0.5))

    def gravel(i):
        fine = noise.fbm(x[i] - 10.0, z[i], 4.0, 3, footprint[i])
        worn = noise.fbm(x[i] + 60.0, z[i], 0.5, 2, footprint[i])  # metre-scale wear, seen from afar
        return _rgb(0.6, 0.55, 0.45) * ((0.7 + 0.6 * fine) * (0.75 + 0.5 * worn))[:, None]

    def grass(i):
        fw = footprint[i]
        blades = noise.fbm(x[i], z[i], 5.0, 3, fw)
        patches = noise.fbm(x[i] + 40.0, z[i] - 20.0, 0.25, 3, fw)
        tint = mix(_rgb(0.2, 0.4, 0.12), _rgb(0.45, 0.45, 0.2), np.clip(patches * 1.6 - 0.5, 0.0, 1.0))
        return tint * (0.6 + 0.7 * blades)[:, None]

    color = np.zeros((len(x), 3), dtype=np.float32)
    _regions(edge_distance, [-np.inf, 0.0, np.inf], footprint, [gravel, grass], color)
    return color


def ground_albedo(scene: Scene, x: np.ndarray, z: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Albedo (M, 3) of the ground plane at world points (x, 0, z)."""
    color = _street_ground(scene, x, z, footprint) if scene.kind == "street" else _park_ground(scene, x, z, footprint)
    return color * scene.ground_tint


def _facade(scene: Scene, hits: SurfaceHits, brick: bool) -> np.ndarray:
    obj = scene.objects
    noise = scene.noise
    base = obj.color[hits.index]
    bay, floor, window_w, window_h = (obj.params[hits.index, i] for i in range(4))
    fw = hits.footprint
    u, v = hits.u, hits.v
    offset = _pattern_offset(scene, hits)
    shade = 0.8 + 0.4 * noise.fbm(u + offset, v, 0.4, 2, fw)  # large-scale grime
    if brick:
        row = np.floor(v / BRICK_ROW)
        shifted = u + 0.5 * BRICK_LENGTH * (row.astype(np.int64) & 1)
        brick_cov = pulse(shifted, BRICK_LENGTH, 1 - MORTAR / BRICK_LENGTH, fw) * pulse(v, BRICK_ROW, 1 - MORTAR / BRICK_ROW, fw)
        variation = noise.lattice(np.floor(shifted / BRICK_LENGTH).astype(np.int64), row.astype(np.int64))
        fade = np.clip(2.0 - 4.0 * fw / BRICK_ROW, 0.0, 1.0)
        bricks = base * (shade * (1.0 + fade * 0.35 * (variation - 0.5)))[:, None]
        wall = mix(_rgb(0.72, 0.7, 0.66) * shade[:, None], bricks, brick_cov)
    else:
        wall = base * (shade * (0.85 + 0.3 * noise.fbm(u, v - offset, 1.5, 3, fw)))[:, None]
    top = scene.objects.half[hits.index, 1] * 2.0
    in_wall = band(v, WINDOW_SILL - 0.1, top - 0.8, fw)
    frame_u = pulse(u - 0.5 * bay * (1 - window_w) + 0.08, bay, window_w + 0.16 / bay, fw)
    frame_v = pulse(v - WINDOW_SILL + 0.08, floor, window_h + 0.16 / floor, fw)
    glass_u = pulse(u - 0.5 * bay * (1 - window_w), bay, window_w, fw)
    glass_v = pulse(v - WINDOW_SILL, floor, window_h, fw)
    pane = noise.lattice(np.floor(u / bay).astype(np.int64) + 7 * hits.index, np.floor((v - WINDOW_SILL) / floor).astype(np.int64))
    glass = _rgb(0.1, 0.13, 0.18) + (0.35 * pane)[:, None] * _rgb(0.7, 0.8, 1.0)
    color = mix(wall, _rgb(0.85, 0.84, 0.8), frame_u * frame_v * in_wall)
    color = mix(color, glass, glass_u * glass_v * in_wall)
    roof = np.nonzero(hits.axis == 1)[0]
    if len(roof):
        gravel = noise.fbm(hits.point[roof, 0], hits.point[roof, 2], 3.0, 3, fw[roof])
        color[roof] = _rgb(0.3, 0.29, 0.28) * (0.7 + 0.6 * gravel)[:, None]
    return color


def _car_body(scene: Scene, hits: SurfaceHits) -> np.ndarray:
    base = scene.objects.color[hits.index]
    fw = hits.footprint
    paint = base * (0.9 + 0.2 * scene.noise.fbm(hits.u, hits.v, 1.5, 3, fw))[:, None]
    color = mix(paint, paint * 0.5, band(hits.v, 0.55, 0.6, fw))
    tyres = _rgb(0.05, 0.05, 0.05) * (0.8 + 0.4 * scene.noise.fbm(hits.u, hits.v, 4.0, 2, fw))[:, None]
    return mix(color, tyres, band(hits.v, -np.inf, 0.32, fw))


def _car_cabin(scene: Scene, hits: SurfaceHits, glass_x: np.ndarray) -> np.ndarray:
    """A cabin's colour; `glass_x` (M,) is the horizontal coordinate of the glass's reflections."""
    obj = scene.objects
    base = obj.color[hits.index]
    fw = hits.footprint
    half = obj.half[hits.index]
    bottom = -(obj.center[hits.index, 1].astype(np.float32) + half[:, 1])
    length = 2 * half[:, 2]
    height_band = band(hits.v - bottom, 0.06, 2 * half[:, 1] - 0.05, fw)
    # Side windows (x faces, u along the car) have three pillars; the windscreens (z faces, u across) two.
    pillars = band(hits.u, 0.12, length - 0.12, fw) * (1.0 - band(hits.u, 0.5 * length - 0.06, 0.5 * length + 0.06, fw))
    side_glass = np.where(hits.axis == 0, pillars, band(hits.u, 0.12, 2 * half[:, 0] - 0.12, fw))
    glass = _rgb(0.08, 0.1, 0.13) + (0.25 * scene.noise.fbm(glass_x, hits.v, 0.7, 2))[:, None]
    color = mix(base, glass, height_band * side_glass)
    return np.where((hits.axis == 1)[:, None], base, color)


def _foliage(scene: Scene, hits: SurfaceHits) -> np.ndarray:
    p = hits.point
    fw = hits.footprint
    a = scene.noise.fbm(p[:, 0] + 0.5 * p[:, 1], p[:, 2] - 0.3 * p[:, 1], 2.5, 3, fw)
    b = scene.noise.fbm(p[:, 1] + 0.2 * p[:, 0] + 50.0, p[:, 2] + 0.7 * p[:, 0], 2.5, 3, fw)
    leaves = 0.5 * (a + b)
    base = scene.objects.color[hits.index]
    color = mix(base, base * _rgb(1.6, 1.5, 0.8), np.clip((leaves - 0.5) * 3.0, 0.0, 1.0))
    return color * (0.5 + 1.0 * leaves)[:, None]


def _rough(scene: Scene, hits: SurfaceHits, freq_u: float, freq_v: float, contrast: float) -> np.ndarray:
    base = scene.objects.color[hits.index]
    grain = scene.noise.fbm(hits.u * (freq_u / freq_v) + _pattern_offset(scene, hits), hits.v, freq_v, 3, hits.footprint)
    return base * (1.0 - contrast / 2 + contrast * grain)[:, None]


def _wood(scene: Scene, hits: SurfaceHits) -> np.ndarray:
    slats = pulse(hits.v, 0.12, 0.8, hits.footprint)
    return mix(_rgb(0.12, 0.1, 0.08), _rough(scene, hits, 0.8, 6.0, 0.5), slats)


def object_albedo(scene: Scene, hits: SurfaceHits) -> np.ndarray:
    """Albedo (M, 3) of object hit points, dispatched per material."""
    out = np.empty((len(hits.index), 3), dtype=np.float32)
    material = scene.objects.material[hits.index]
    for m in np.unique(material):
        sel = np.nonzero(material == m)[0]
        sub = hits.take(sel)
        if m == Material.BRICK or m == Material.PLASTER:
            out[sel] = _facade(scene, sub, brick=m == Material.BRICK)
        elif m == Material.CAR_BODY:
            out[sel] = _car_body(scene, sub)
        elif m == Material.CAR_CABIN:
            out[sel] = _car_cabin(scene, sub, sub.point[:, 0])
        elif m == Material.VEHICLE_CABIN:
            # Along the face rather than world x: a world-fixed pattern would slide over a moving car.
            out[sel] = _car_cabin(scene, sub, sub.u)
        elif m == Material.FOLIAGE:
            out[sel] = _foliage(scene, sub)
        elif m == Material.BARK:
            out[sel] = _rough(scene, sub, 6.0, 1.5, 0.7)
        elif m == Material.METAL:
            out[sel] = _rough(scene, sub, 3.0, 3.0, 0.35)
        elif m == Material.ROCK:
            out[sel] = _rough(scene, sub, 4.0, 4.0, 0.6)
        elif m == Material.WOOD:
            out[sel] = _wood(scene, sub)
        else:
            raise ValueError(f"object material {m} has no albedo function")
    return out
