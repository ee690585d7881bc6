"""How the car of an evaluation world drives, and what its camera sees of it.

Unlike the demo's motions (`trajectory.py`: a steady step with a little noise), the car here
plans its speed along the path as a driver does: at most its cruise speed, slow enough for each
bend's lateral acceleration, stopping at junctions and in traffic for a while, and never
accelerating or braking harder than it can. Its lateral offset follows its lane, with lane
changes (or, on a one-lane street, a swerve around something and back) and a slow wander. Its body
is a damped spring in pitch, roll and heave, driven by the car's own acceleration and by an uneven
road, and the camera is mounted on the body with a small misalignment.

The result is exact: the poses are the camera's (`T_world_cam`, the camera axes of
docs/conventions.md) at the frames' instants, and nothing is added to them afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import gaussian_filter1d

from vid2depth.data.synthetic.roads import ROAD_STEP, Junction, Road
from vid2depth.data.synthetic.trajectory import rotation_ry_rx_rz, smooth_noise

if TYPE_CHECKING:
    from vid2depth.data.synthetic.family import CameraParams, DrivingParams

MAX_SPEED = 14.0
"""No car of the family drives faster, m/s."""
WHEELBASE = 2.7
"""Distance between the axles, m: the road's unevenness under the two axles pitches the body."""
TRACK = 1.55
"""Distance between the left and right wheels, m: the unevenness under them rolls the body."""
SIMULATION_STEP = 0.005
"""Time step (s) of the body's spring-damper: 80 steps a period at the stiffest suspension (2.5 Hz)."""
_SPEED_SMOOTHING = 3.0
"""Standard deviation (m of arclength) that rounds the corners of the planned speed profile."""


@dataclass(frozen=True)
class Drive:
    """A drive sampled at F frame instants `1 / fps` apart."""

    distances: np.ndarray  # (F,) float64, the car's arclength along the path, metres
    lateral: np.ndarray  # (F,) float64, its lateral offset from the centre line (positive right)
    speed: np.ndarray  # (F,) float64, m/s along the path
    T_world_cam: np.ndarray  # (F, 4, 4) float64, the camera's poses in the scene's world frame


def plan_speed(path: Road, junctions: tuple[Junction, ...], style: DrivingParams, lane: float, rng: np.random.Generator,
               s_end: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planned speed along the path from arclength 0 to `s_end`, and the stops.

    Returns the grid s (L,), the speed there (L,) m/s, and the dwell (L,) s at each grid point
    (non-zero only at a stop, where the speed is 0).
    """
    s = np.arange(0.0, s_end + ROAD_STEP / 2, ROAD_STEP)
    corr = 100.0 / ROAD_STEP  # the desired speed changes over ~100 m
    desired = style.cruise_speed * np.clip(1.0 + style.speed_variation * smooth_noise(rng, len(s), corr), 0.4, 1.6)
    # The curvature of the car's own lane: a right turn (positive) is tighter for a right lane.
    curvature = path.curvature_at(s)
    curvature = curvature / np.maximum(1.0 - curvature * lane, 0.3)
    with np.errstate(divide="ignore"):
        bend = np.sqrt(style.lateral_acceleration / np.abs(curvature))
    limit = np.minimum(np.minimum(desired, bend), MAX_SPEED)
    stops = [j.arclength - 3.0 for j in junctions if rng.random() < style.junction_stop_probability]
    stops += list(rng.uniform(0.0, s_end, rng.poisson(style.stops_per_km * s_end / 1000.0)))
    dwell = np.zeros(len(s))
    for stop in stops:
        if 0.0 < stop < s_end:
            k = int(round(stop / ROAD_STEP))
            limit[k] = 0.0
            dwell[k] = style.stop_seconds * rng.uniform(0.5, 1.5)
    # Braking backwards from every limit, then accelerating forwards from every stop.
    speed = limit.copy()
    for k in range(len(s) - 2, -1, -1):
        speed[k] = min(speed[k], np.sqrt(speed[k + 1] ** 2 + 2.0 * style.deceleration * ROAD_STEP))
    for k in range(1, len(s)):
        speed[k] = min(speed[k], np.sqrt(speed[k - 1] ** 2 + 2.0 * style.acceleration * ROAD_STEP))
    # Rounded, and never above the unrounded profile (so the stops stay stops). Rounding the
    # squared speed keeps the bound on the acceleration, which is half its slope along s.
    squared = speed**2
    squared = np.minimum(gaussian_filter1d(squared, _SPEED_SMOOTHING / ROAD_STEP, mode="nearest"), squared)
    return s, np.sqrt(squared), dwell


def _timetable(s: np.ndarray, speed: np.ndarray, dwell: np.ndarray):
    """Node times and the nodes' (s, speed), with each stop's node doubled by its dwell; between
    two nodes the acceleration is constant, so the time between them is 2 ds / (v0 + v1)."""
    dt = 2.0 * np.diff(s) / np.maximum(speed[1:] + speed[:-1], 1e-6)
    arrive = np.concatenate([[0.0], np.cumsum(dt)])
    waited = np.concatenate([[0.0], np.cumsum(dwell)[:-1]])  # dwell before arriving at each node
    t_in, t_out = arrive + waited, arrive + waited + dwell
    stop = dwell > 0
    order = np.argsort(np.concatenate([t_in, t_out[stop]]), kind="stable")
    times = np.concatenate([t_in, t_out[stop]])[order]
    nodes_s = np.concatenate([s, s[stop]])[order]
    nodes_v = np.concatenate([speed, speed[stop]])[order]
    return times, nodes_s, nodes_v


def _at_times(t: np.ndarray, times: np.ndarray, nodes_s: np.ndarray, nodes_v: np.ndarray):
    """Arclength, speed and acceleration at times `t` under constant acceleration between nodes."""
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    span = np.maximum(times[i + 1] - times[i], 1e-12)
    accel = (nodes_v[i + 1] - nodes_v[i]) / span
    tau = np.clip(t - times[i], 0.0, span)
    return nodes_s[i] + nodes_v[i] * tau + 0.5 * accel * tau**2, nodes_v[i] + accel * tau, accel


def _spring(inputs: np.ndarray, hz: float, damping: float) -> np.ndarray:
    """A damped spring's response x (T,) to its rest position `inputs` (T,) every `SIMULATION_STEP`,
    starting at rest there: x'' = w^2 (input - x) - 2 damping w x'."""
    omega = 2.0 * np.pi * hz
    x, v = float(inputs[0]), 0.0
    out = np.empty(len(inputs))
    for k, target in enumerate(inputs):
        v += SIMULATION_STEP * (omega**2 * (target - x) - 2.0 * damping * omega * v)
        x += SIMULATION_STEP * v
        out[k] = x
    return out


def lane_offsets(s: np.ndarray, speed: np.ndarray, junctions: tuple[Junction, ...], style: DrivingParams,
                 lanes: int, lane_width: float, rng: np.random.Generator) -> np.ndarray:
    """The car's lateral offset (L,) at grid arclengths `s`: its lane's centre, lane changes (with
    one lane, a swerve of 0.6-1.2 m to the left and back) and a slow wander."""
    lane = int(rng.integers(lanes))
    lateral = np.full(len(s), (lane + 0.5) * lane_width)
    events = np.sort(rng.uniform(s[0], s[-1], rng.poisson(style.lane_changes_per_km * (s[-1] - s[0]) / 1000.0)))
    busy_until = -np.inf
    for start in events:
        near_junction = any(j.arclength - 30.0 < start < j.arclength + 60.0 for j in junctions)
        length = max(8.0, np.interp(start, s, speed) * style.lane_change_seconds)
        if start < busy_until or near_junction:
            continue
        ramp = np.clip((s - start) / length, 0.0, 1.0)
        ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
        if lanes > 1:
            lane = lane + 1 if lane < lanes - 1 else lane - 1
            target = (lane + 0.5) * lane_width
            lateral = lateral + ramp * (target - lateral[-1])
            busy_until = start + length
        else:
            swerve = -rng.uniform(0.6, 1.2)
            hold = rng.uniform(15.0, 40.0)
            back = 0.5 - 0.5 * np.cos(np.pi * np.clip((s - start - length - hold) / length, 0.0, 1.0))
            lateral = lateral + swerve * (ramp - back)
            busy_until = start + 2 * length + hold
    wander = style.lane_wander * smooth_noise(rng, len(s), 30.0 / ROAD_STEP)
    return lateral + wander


def drive(path: Road, junctions: tuple[Junction, ...], style: DrivingParams, mount: CameraParams, lanes: int,
          lane_width: float, fps: float, num_frames: int, rng: np.random.Generator) -> Drive:
    """Drive `num_frames` frames along `path` from arclength 0 (see the module doc)."""
    if num_frames < 1 or not fps > 0:
        raise ValueError(f"need >= 1 frame and fps > 0, got {num_frames} and {fps}")
    duration = (num_frames - 1) / fps
    s_end = MAX_SPEED * duration + 30.0
    if s_end > path.s_table[-1] - 10.0:
        raise ValueError(f"the path ends at {path.s_table[-1]:.0f} m, short of the {s_end:.0f} m a drive may need")
    s, speed, dwell = plan_speed(path, junctions, style, 0.5 * lane_width, rng, s_end)
    lateral_grid = lane_offsets(s, speed, junctions, style, lanes, lane_width, rng)
    times, nodes_s, nodes_v = _timetable(s, speed, dwell)

    # The car's ground track and its direction of travel along the grid.
    x, z, _ = path.frame_at(s, lateral_grid)
    dx, dz = np.gradient(x, s), np.gradient(z, s)
    yaw_grid = np.unwrap(np.arctan2(dx, dz))
    stretch = np.hypot(dx, dz)  # metres of track per metre of path
    curvature_grid = np.gradient(yaw_grid, s) / stretch

    # The body's springs, simulated finely over the whole drive.
    t_fine = np.arange(0.0, duration + SIMULATION_STEP / 2, SIMULATION_STEP)
    s_fine, v_fine, a_fine = _at_times(t_fine, times, nodes_s, nodes_v)
    track_speed = v_fine * np.interp(s_fine, s, stretch)
    a_lat = track_speed**2 * np.interp(s_fine, s, curvature_grid)
    road = [style.road_roughness * smooth_noise(rng, len(s), style.roughness_length / ROAD_STEP) for _ in range(2)]
    left, right = (np.interp(s_fine, s, h) for h in road)  # under the front wheels
    rear_left, rear_right = (np.interp(s_fine - WHEELBASE, s, h) for h in road)
    heave_input = 0.25 * (left + right + rear_left + rear_right)
    pitch_input = np.deg2rad(style.pitch_per_acceleration_deg) * a_fine + (
        0.5 * (left + right) - 0.5 * (rear_left + rear_right)) / WHEELBASE
    roll_input = -np.deg2rad(style.roll_per_acceleration_deg) * a_lat + (
        0.5 * (left + rear_left) - 0.5 * (right + rear_right)) / TRACK
    body = [_spring(u, style.suspension_hz, style.suspension_damping) for u in (heave_input, pitch_input, roll_input)]

    t = np.arange(num_frames) / fps
    index = np.clip(np.round(t / SIMULATION_STEP).astype(np.int64), 0, len(t_fine) - 1)
    distances, frame_speed, _ = _at_times(t, times, nodes_s, nodes_v)
    lateral = np.interp(distances, s, lateral_grid)
    heave, pitch, roll = (b[index] for b in body)
    jitter = [np.deg2rad(style.vibration_deg) * rng.standard_normal(num_frames) for _ in range(3)]
    fx, fz, _ = path.frame_at(distances, lateral)
    R_body = rotation_ry_rx_rz(np.interp(distances, s, yaw_grid), pitch, roll)
    R_mount = rotation_ry_rx_rz(*np.deg2rad([[mount.yaw_deg], [mount.pitch_deg], [mount.roll_deg]]))
    R_jitter = rotation_ry_rx_rz(*jitter)
    T = np.tile(np.eye(4), (num_frames, 1, 1))
    T[:, :3, :3] = R_body @ R_mount @ R_jitter
    # The camera `height` above the ground and `forward` of the pitch centre, in the body's frame;
    # a bump lifts the body (y is down).
    body_origin = np.stack([fx, -heave, fz], axis=1)
    T[:, :3, 3] = body_origin + R_body @ np.array([0.0, -mount.height, mount.forward])
    return Drive(distances, lateral, frame_speed, T)
