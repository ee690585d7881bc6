"""Ego-motion evaluation (ATE over snippets) and trajectory files that other tools read.

ATE follows SfMLearner's ``kitti_eval/pose_evaluation_utils.compute_ate``, the code behind the
ego-motion tables the paper compares against (its Table 2): for one snippet of L frames, both
trajectories are expressed relative to the snippet's first frame, the first positions are made
equal, one least-squares scale ``s = sum(gt * pred) / sum(pred^2)`` is fitted, and the error is

    ate_sfmlearner = sqrt(sum_k |s pred_k - gt_k|^2) / L

(the root of the *summed* squared error divided by the number of frames, which is not an RMSE).
The true RMSE, ``sqrt(sum_k |s pred_k - gt_k|^2 / L)``, is reported next to it. Both are then
averaged over all snippets of the sequence (mean and population standard deviation).

Poses are 4x4 numpy arrays; trajectories are camera-to-world ``T_world_cam`` (N, 4, 4).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ATE_KEYS: tuple[str, ...] = ("ate_sfmlearner", "ate_rmse")
"""``ate_sfmlearner``: the field's number (paper Table 2); ``ate_rmse``: the true RMSE."""


def _check_poses(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name} contains non-finite values")
    return poses


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Exact inverse of rigid transforms `(..., 4, 4)`."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """The angle of each rotation `(..., 3, 3)`, degrees: of `R_pred^T R_true`, the rotation error."""
    cos = (np.trace(np.asarray(R, dtype=np.float64), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_angle_deg(t_pred: np.ndarray, t_true: np.ndarray) -> np.ndarray:
    """The angle between predicted and true translations `(..., 3)`, degrees: what a monocular
    motion, known up to scale, gets right of its direction (a zero vector counts as 90)."""
    t_pred, t_true = np.asarray(t_pred, dtype=np.float64), np.asarray(t_true, dtype=np.float64)
    norms = np.linalg.norm(t_pred, axis=-1) * np.linalg.norm(t_true, axis=-1)
    cos = (t_pred * t_true).sum(-1) / np.maximum(norms, 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def pose_vectors_to_matrices(vectors: np.ndarray) -> np.ndarray:
    """`(M, 6)` pose vectors (tx, ty, tz, rx, ry, rz), ``R = Rx Ry Rz``, to `(M, 4, 4)`."""
    vectors = np.asarray(vectors, dtype=np.float64)
    if vectors.ndim != 2 or vectors.shape[1] != 6:
        raise ValueError(f"pose vectors must have shape (M, 6), got {vectors.shape}")
    T = np.tile(np.eye(4), (len(vectors), 1, 1))
    # Intrinsic x-y-z (capital letters in scipy) composes Rx @ Ry @ Rz, the release's order.
    angles = np.clip(vectors[:, 3:], -np.pi, np.pi)
    if len(vectors):
        T[:, :3, :3] = Rotation.from_euler("XYZ", angles).as_matrix()
    T[:, :3, 3] = vectors[:, :3]
    return T


def chain_trajectory(egomotion: np.ndarray) -> np.ndarray:
    """Chain relative motions ``T_k_{k+1}`` into the trajectory ``T_0_k``.

    Args:
        egomotion: `(N-1, 4, 4)` matrices or `(N-1, 6)` pose vectors, vector k = ``T_k_{k+1}``
            (the ego-motion network's output convention).
    Returns:
        `(N, 4, 4)` camera-to-first-camera poses; entry 0 is the identity.
    """
    egomotion = np.asarray(egomotion, dtype=np.float64)
    if egomotion.ndim == 2 and egomotion.shape[1] == 6:
        egomotion = pose_vectors_to_matrices(egomotion)
    egomotion = _check_poses(egomotion, "egomotion")
    poses = np.empty((len(egomotion) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k, T_k_next in enumerate(egomotion):
        poses[k + 1] = poses[k] @ T_k_next
    return poses


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """``inverse(P_0) @ P_k`` for camera-to-world poses `(L, 4, 4)`: the snippet seen from its first frame."""
    poses = _check_poses(poses, "poses")
    return invert_rigid(poses[0])[None] @ poses


def snippet_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> dict[str, float]:
    """ATE of one snippet, positions `(L, 3)` relative to its first frame (see the module doc).

    Returns ``{"ate_sfmlearner", "ate_rmse", "scale"}``.
    """
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    if gt_xyz.shape != pred_xyz.shape or gt_xyz.ndim != 2 or gt_xyz.shape[1] != 3:
        raise ValueError(f"positions must both be (L, 3), got {gt_xyz.shape} and {pred_xyz.shape}")
    pred_xyz = pred_xyz + (gt_xyz[0] - pred_xyz[0])[None]
    denominator = float(np.sum(pred_xyz**2))
    # A prediction of no motion at all cannot be scaled; it is scored as it stands.
    scale = float(np.sum(gt_xyz * pred_xyz)) / denominator if denominator > 0 else 1.0
    squared = float(np.sum((scale * pred_xyz - gt_xyz) ** 2))
    length = gt_xyz.shape[0]
    return {
        "ate_sfmlearner": float(np.sqrt(squared) / length),
        "ate_rmse": float(np.sqrt(squared / length)),
        "scale": scale,
    }


def snippet_starts(num_frames: int, seq_length: int) -> range:
    """Start index of every snippet of `seq_length` consecutive frames (all of them, stride 1)."""
    if seq_length < 2:
        raise ValueError(f"snippet length must be >= 2, got {seq_length}")
    if num_frames < seq_length:
        raise ValueError(f"a sequence of {num_frames} frames has no snippet of {seq_length} frames")
    return range(num_frames - seq_length + 1)


def ate_over_snippets(gt_poses: np.ndarray, pred_snippets: np.ndarray) -> dict:
    """ATE of every snippet against the ground truth, then mean and std over snippets.

    Args:
        gt_poses: `(N, 4, 4)` camera-to-world ground truth of the whole sequence.
        pred_snippets: `(S, L, 4, 4)` predicted poses of snippet ``s`` (frames ``s .. s+L-1``)
            relative to its first frame, ``S = N - L + 1``.
    Returns:
        ``{"ate_sfmlearner": {"mean", "std"}, "ate_rmse": {"mean", "std"}, "num_snippets",
        "seq_length", "scale_median"}``.
    """
    gt_poses = _check_poses(gt_poses, "ground-truth poses")
    pred_snippets = np.asarray(pred_snippets, dtype=np.float64)
    if pred_snippets.ndim != 4 or pred_snippets.shape[2:] != (4, 4):
        raise ValueError(f"predicted snippets must have shape (S, L, 4, 4), got {pred_snippets.shape}")
    num_snippets, seq_length = pred_snippets.shape[:2]
    starts = snippet_starts(len(gt_poses), seq_length)
    if num_snippets != len(starts):
        raise ValueError(
            f"{num_snippets} predicted snippets of {seq_length} frames for a sequence of "
            f"{len(gt_poses)} frames, which has {len(starts)}"
        )
    per_snippet = [
        snippet_ate(relative_to_first(gt_poses[s : s + seq_length])[:, :3, 3], pred_snippets[i][:, :3, 3])
        for i, s in enumerate(starts)
    ]
    result: dict = {}
    for key in ATE_KEYS:
        values = np.array([m[key] for m in per_snippet])
        result[key] = {"mean": float(values.mean()), "std": float(values.std())}
    result["num_snippets"] = num_snippets
    result["seq_length"] = seq_length
    result["scale_median"] = float(np.median([m["scale"] for m in per_snippet]))
    return result


def true_snippet_motions(poses: np.ndarray, seq_length: int) -> np.ndarray:
    """`(S, seq_length - 1, 4, 4)`: the true motions ``T_k_{k+1}`` of every snippet of a sequence
    whose ground truth is `poses` `(N, 4, 4)` (camera-to-world), snippet by snippet as
    `snippet_starts` orders them."""
    poses = _check_poses(poses, "poses")
    steps = invert_rigid(poses[:-1]) @ poses[1:]
    return np.stack([steps[s : s + seq_length - 1] for s in snippet_starts(len(poses), seq_length)])


def vehicle_chord(R: np.ndarray) -> np.ndarray:
    """`(..., 3)` the unit chord ``(z + R z) / |z + R z|`` of rotations `R` `(..., 3, 3)`: the
    direction a car looking along its optical axis ``z`` drives while it turns by `R`
    (`vid2depth.models.pose_net.vehicle_motion`)."""
    forward = np.array([0.0, 0.0, 1.0])
    chord = forward + np.asarray(R, dtype=np.float64) @ forward
    return chord / np.linalg.norm(chord, axis=-1, keepdims=True)


VEHICLE_OFFSETS = {"none": (), "vertical": (1,), "both": (0, 1)}
"""`vehicle_floors`' offsets of the chord: none, the vertical component (`model.travel_offset=vertical`)
or the vertical and the sideways one."""


def vehicle_floors(poses: np.ndarray, seq_length: int) -> dict[str, float]:
    """What the vehicle motion model could score on a sequence if its rotations were exact.

    For each offset of `VEHICLE_OFFSETS`, the mean snippet ATE (SfMLearner) of the true rotations
    with the translation along their chord (`vehicle_chord`), at the snippet's mean true step
    length (`model.constant_speed`), the chord tilted by the snippet's mean true offset from it in
    the offset's components. What is left is what that model cannot express: with "none", the
    direction of travel off the optical axis (a camera mounted pitched or turned on its car);
    with "vertical", the sideways part of it; with every offset, its change within a snippet and
    the ratio of the snippet's step lengths.
    """
    true = true_snippet_motions(poses, seq_length)
    steps = np.linalg.norm(true[..., :3, 3], axis=-1, keepdims=True)  # (S, L - 1, 1)
    chord = vehicle_chord(true[..., :3, :3])
    offset = (true[..., :3, 3] / np.maximum(steps, 1e-12) - chord).mean(axis=1, keepdims=True)  # (S, 1, 3)
    floors = {}
    for name, axes in VEHICLE_OFFSETS.items():
        direction = chord.copy()
        direction[..., list(axes)] += offset[..., list(axes)]
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        motions = true.copy()
        motions[..., :3, 3] = steps.mean(axis=1, keepdims=True) * direction
        snippets = np.stack([chain_trajectory(m) for m in motions])
        floors[name] = ate_over_snippets(poses, snippets)["ate_sfmlearner"]["mean"]
    return floors


def travel_direction_deg(poses: np.ndarray) -> tuple[float, float]:
    """`(yaw, pitch)` in degrees of the mean direction of travel in the camera's frame over a
    sequence `poses` `(N, 4, 4)`: the mean of its frame-to-frame translations ``T_k_{k+1}``; yaw
    positive to the right (``+x``), pitch positive upwards (``-y``). Zero for a camera that looks
    along the way it travels."""
    poses = _check_poses(poses, "poses")
    if len(poses) < 2:
        raise ValueError(f"a direction of travel needs >= 2 poses, got {len(poses)}")
    x, y, z = (invert_rigid(poses[:-1]) @ poses[1:])[:, :3, 3].mean(axis=0)
    if x == y == z == 0:
        raise ValueError("the sequence does not move: it has no direction of travel")
    return float(np.degrees(np.arctan2(x, z))), float(np.degrees(np.arctan2(-y, np.hypot(x, z))))


def format_ate(results: dict[str, dict], method: str = "vid2depth") -> str:
    """A table of ATE per sequence, both numbers clearly labelled."""
    lines = [
        "| Method | Sequence | Snippets | ATE (SfMLearner; paper Table 2) | ATE (true RMSE) |",
        "|---|---|---|---|---|",
    ]
    for name, r in results.items():
        sfm, rmse = r["ate_sfmlearner"], r["ate_rmse"]
        lines.append(
            f"| {method} | {name} | {r['num_snippets']} x {r['seq_length']} | "
            f"{sfm['mean']:.4f} ± {sfm['std']:.4f} | {rmse['mean']:.4f} ± {rmse['std']:.4f} |"
        )
    lines.append(
        "ATE (SfMLearner) = sqrt(sum of squared errors) / frames per snippet; "
        "true RMSE = sqrt(mean squared error). Metres after per-snippet scale alignment."
    )
    return "\n".join(lines)


def write_tum_trajectory(path: str | Path, poses: np.ndarray, timestamps: Sequence[float] | None = None) -> None:
    """Write `(N, 4, 4)` poses as TUM lines ``t tx ty tz qx qy qz qw`` (evo's ``tum`` reader).

    Timestamps default to the frame index (seconds).
    """
    poses = _check_poses(poses, "poses")
    timestamps = np.arange(len(poses), dtype=np.float64) if timestamps is None else np.asarray(timestamps, float)
    if timestamps.shape != (len(poses),):
        raise ValueError(f"{timestamps.shape[0]} timestamps for {len(poses)} poses")
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # (x, y, z, w), TUM's order
    lines = [
        " ".join(f"{x:.9f}" for x in (t, *T[:3, 3], *q)) for t, T, q in zip(timestamps, poses, quats)
    ]
    Path(path).write_text("\n".join(lines) + "\n")


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (timestamps `(N,)`, poses `(N, 4, 4)`); '#' lines are comments."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trajectory file {path} does not exist")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise ValueError(f"{path}:{number}: expected 8 numbers (t tx ty tz qx qy qz qw), got {len(fields)}")
        rows.append([float(x) for x in fields])
    data = np.array(rows, dtype=np.float64).reshape(-1, 8)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, 3] = data[:, 1:4]
    if len(data):
        poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
    return data[:, 0], poses
