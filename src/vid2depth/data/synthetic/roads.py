"""Street networks of the evaluation worlds: a path of straights, bends and 90-degree turns at
junctions, and the side streets that meet it there.

The frame is the scene's (`scene.py`): x right, y down, z forward, the ground the plane y = 0. A
road's centre line is tabulated every `ROAD_STEP` metres of arclength from its curvature, so it can
turn any way (the demo's `Route` is a function x = f(z) and cannot turn by 90 degrees). Headings
are angles from +z towards +x, so a positive curvature turns right, and lateral offsets are
positive to the right of the direction of travel, as for `Route`.

A `RoadNetwork` answers what a scene's route answers (`frame_at`, `s_table` of the camera's path,
`lateral_and_arclength` for the ground's markings), the last one against the nearest road of the
network, so the ground of a junction is the union of its streets.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

if TYPE_CHECKING:
    from vid2depth.data.synthetic.family import StreetParams

ROAD_STEP = 0.25
"""Arclength between the tabulated points of a centre line, metres."""
_NEAREST_STEP = 0.5
"""Spacing of the centre-line samples searched for the nearest road point, metres."""
CURVATURE_BLUR = 2.0
"""Standard deviation (m of arclength) of the Gaussian that rounds a path's curvature steps, so
that a bend is entered gradually, as along a clothoid, rather than with a jump of the steering."""


@dataclass(frozen=True)
class Road:
    """A centre line: its points (x, z) and heading at arclengths `s_table`, `ROAD_STEP` apart."""

    s_table: np.ndarray  # (L,) float64, increasing
    x_table: np.ndarray  # (L,) float64
    z_table: np.ndarray  # (L,) float64
    heading_table: np.ndarray  # (L,) float64, radians, unwrapped

    @staticmethod
    def from_curvature(s: np.ndarray, curvature: np.ndarray, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
                       origin_s: float = 0.0) -> "Road":
        """The road of `curvature` (L,) 1/m at arclengths `s` (L,), `ROAD_STEP` apart, through
        `start` = (x, z, heading) at arclength `origin_s`."""
        heading = np.concatenate([[0.0], np.cumsum(0.5 * (curvature[1:] + curvature[:-1]) * np.diff(s))])
        heading += start[2] - np.interp(origin_s, s, heading)
        # The trapezoid rule on the heading's sine and cosine; 0.25 m steps err by < 1 mm a bend.
        dx = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * np.diff(s))])
        dz = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * np.diff(s))])
        x = dx + start[0] - np.interp(origin_s, s, dx)
        z = dz + start[1] - np.interp(origin_s, s, dz)
        return Road(np.asarray(s, dtype=np.float64), x, z, heading)

    @staticmethod
    def straight(x: float, z: float, heading: float, length: float) -> "Road":
        """A straight road from (x, z) along `heading`, `length` metres long."""
        s = np.arange(0.0, length + ROAD_STEP / 2, ROAD_STEP)
        return Road(s, x + s * np.sin(heading), z + s * np.cos(heading), np.full(len(s), float(heading)))

    def frame_at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0):
        """Ground point (x, z) at arclength `s` shifted `lateral` m to the right, and the heading."""
        heading = np.interp(s, self.s_table, self.heading_table)
        x = np.interp(s, self.s_table, self.x_table) + lateral * np.cos(heading)
        z = np.interp(s, self.s_table, self.z_table) - lateral * np.sin(heading)
        return x, z, heading

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        """Curvature (1/m, positive turning right) at arclengths `s`."""
        mid = 0.5 * (self.s_table[1:] + self.s_table[:-1])
        return np.interp(s, mid, np.diff(self.heading_table) / np.diff(self.s_table))


@dataclass(frozen=True)
class Junction:
    """Where side streets meet the path: the centre (x, z) of the crossing, the path's arclength
    where it enters the junction's square, and whether (and which way) the path turns there."""

    x: float
    z: float
    arclength: float
    turn: int
    """+1 the path turns right, -1 left, 0 it goes straight across."""


@dataclass(frozen=True)
class RoadNetwork:
    """The camera's path and the side streets of its junctions, answering a scene route's queries."""

    path: Road
    side_streets: tuple[Road, ...]
    junctions: tuple[Junction, ...]

    @property
    def roads(self) -> tuple[Road, ...]:
        return (self.path, *self.side_streets)

    @property
    def s_table(self) -> np.ndarray:
        return self.path.s_table

    def frame_at(self, s: np.ndarray, lateral: np.ndarray | float = 0.0):
        """The path's ground point, shifted `lateral` m to the right, and heading (as `Road.frame_at`)."""
        return self.path.frame_at(s, lateral)

    @functools.cached_property
    def _samples(self) -> tuple[cKDTree, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A k-d tree over the roads' points every `_NEAREST_STEP` m, with each point's arclength,
        heading and (x, z), which the nearest-point queries refine."""
        stride = int(round(_NEAREST_STEP / ROAD_STEP))
        s = np.concatenate([road.s_table[::stride] for road in self.roads])
        heading = np.concatenate([road.heading_table[::stride] for road in self.roads])
        points = np.concatenate([np.stack([road.x_table[::stride], road.z_table[::stride]], axis=1)
                                 for road in self.roads])
        return cKDTree(points), s, heading, points[:, 0], points[:, 1]

    def lateral_and_arclength(self, x: np.ndarray, z: np.ndarray):
        """Lateral offset and arclength of ground points (x, z) from the nearest point of the
        nearest road: the nearest tabulated point, moved along its tangent to the foot of the
        perpendicular (exact to ~3 mm on a 10 m radius, less on straights)."""
        x = np.asarray(x, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        tree, s, heading, px, pz = self._samples
        _, nearest = tree.query(np.stack([x.reshape(-1), z.reshape(-1)], axis=1))
        nearest = nearest.reshape(x.shape)
        dx, dz = x - px[nearest], z - pz[nearest]
        sin, cos = np.sin(heading[nearest]), np.cos(heading[nearest])
        return dx * cos - dz * sin, s[nearest] + dx * sin + dz * cos

    def centre_points_near(self, x: float, z: float, radius: float) -> np.ndarray:
        """Centre-line sample points (n, 2) within `radius` m of (x, z)."""
        tree, _, _, px, pz = self._samples
        index = np.asarray(tree.query_ball_point((x, z), radius), dtype=np.int64)
        return np.stack([px[index], pz[index]], axis=1)


MAX_HEADING = np.pi / 2
"""The path's heading stays within this of its start's (turns and bends choose their side so):
then it never runs back across itself."""


def random_network(rng: np.random.Generator, length: float, style: StreetParams, behind: float = 60.0) -> RoadNetwork:
    """A path covering arclengths [-behind, length], starting at the origin heading along +z,
    with the streets of `style` (`block_length`, `junction_probability`, `turn_probability`,
    `turn_radius`, `min_bend_radius`, `side_street_length`).

    Straights of exponentially distributed length (mean `style.block_length`, at least 15 m)
    alternate with events: a junction (with side streets, a 90-degree turn of radius
    `style.turn_radius` or straight across) or a bend of 15-90 degrees. The arclength 0 falls at a
    random point of the first block, so a sequence starts anywhere between two events.
    """
    s0 = -behind - rng.uniform(0.0, style.block_length)
    pieces: list[tuple[float, float]] = []  # (length, curvature)
    events: list[tuple[float, int, float]] = []  # (arclength of the turn's start, turn, radius)
    s, heading = s0, 0.0
    while s < length:
        straight = float(np.clip(rng.exponential(style.block_length), 15.0, 3.0 * style.block_length))
        pieces.append((straight, 0.0))
        s += straight
        if rng.random() < style.junction_probability:
            turn = int(rng.choice([-1, 1])) if rng.random() < style.turn_probability else 0
            if turn and abs(heading + turn * np.pi / 2) > MAX_HEADING + 1e-9:
                turn = -turn
            radius = style.turn_radius
            angle = np.pi / 2 if turn else 0.0
            # A junction gets a straight of the square's length where the path crosses it.
            events.append((s, turn, radius))
            if turn:
                pieces.append((radius * angle, turn / radius))
                s += radius * angle
            else:
                pieces.append((2 * radius, 0.0))
                s += 2 * radius
            heading += turn * angle
        else:
            angle = rng.uniform(np.deg2rad(15.0), np.deg2rad(90.0))
            sign = rng.choice([-1.0, 1.0])
            if abs(heading + sign * angle) > MAX_HEADING:
                sign = -sign
            angle = min(angle, MAX_HEADING - sign * heading)
            radius = rng.uniform(1.0, 3.0) * style.min_bend_radius
            pieces.append((radius * angle, sign / radius))
            s += radius * angle
            heading += sign * angle
    pieces.append((60.0, 0.0))
    grid = np.arange(s0, s0 + sum(p[0] for p in pieces) + ROAD_STEP / 2, ROAD_STEP)
    edges = s0 + np.cumsum([0.0] + [p[0] for p in pieces])
    curvature = np.array([p[1] for p in pieces])[np.clip(np.searchsorted(edges, grid, side="right") - 1, 0,
                                                         len(pieces) - 1)]
    curvature = gaussian_filter1d(curvature, CURVATURE_BLUR / ROAD_STEP, mode="nearest")
    path = Road.from_curvature(grid, curvature)
    side_streets, junctions = [], []
    for start, turn, radius in events:
        # The junction's centre: where the centre lines before and after it meet.
        x_in, z_in, h_in = (float(v) for v in path.frame_at(start - 5 * CURVATURE_BLUR))
        end = start + (radius * np.pi / 2 if turn else 2 * radius)
        if turn:
            x_out, z_out, h_out = (float(v) for v in path.frame_at(end + 5 * CURVATURE_BLUR))
            # Solve (x_in, z_in) + a d_in = (x_out, z_out) + b d_out for a.
            d_in, d_out = np.array([np.sin(h_in), np.cos(h_in)]), np.array([np.sin(h_out), np.cos(h_out)])
            a, _ = np.linalg.solve(np.stack([d_in, -d_out], axis=1), [x_out - x_in, z_out - z_in])
            cx, cz = x_in + a * d_in[0], z_in + a * d_in[1]
            # Side streets: straight on, and the way the path does not turn.
            arms = (h_in, h_out + np.pi)
        else:
            a = (start + radius) - (start - 5 * CURVATURE_BLUR)
            cx, cz = x_in + a * np.sin(h_in), z_in + a * np.cos(h_in)
            arms = (h_in + np.pi / 2, h_in - np.pi / 2)
        junctions.append(Junction(float(cx), float(cz), float(start), turn))
        side_streets.extend(Road.straight(cx, cz, h, style.side_street_length) for h in arms)
    return RoadNetwork(path, tuple(side_streets), tuple(junctions))
