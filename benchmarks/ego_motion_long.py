"""The demo's system trained for longer: ATE and depth error of every step checkpoint.

Not part of `make bench` (it trains for 30 minutes). It renders the demo's street data (or reuses
it), trains one model with exactly the demo's settings (`vid2depth demo`'s config; `--set` changes
any field) for a wall-clock budget, keeps a checkpoint every `--every` steps, and then evaluates
each one on the demo's held-out test scene: ego-motion ATE (SfMLearner, 3-frame snippets) against
the mean-training-motion baseline, and depth Abs Rel (median-scaled, 80 m cap). Where the run
keeps an exponential moving average (`train.ema_decay`), the raw weights of each checkpoint are
evaluated too. Beside the ATE, what it is made of (`motion_errors`: the translation's direction
and its biases, the pitch's bias, the yaw's gain, the ratio of each snippet's two step lengths),
the ATE with the true step ratio put back (`with_true_step_ratio`) or one true rotation component
(`with_true_rotation`), and what the vehicle model could score with exact rotations
(`vehicle_floors`). It writes OUT/ego_motion_long.json and OUT/ego_motion_long.png.

    .venv/bin/python benchmarks/ego_motion_long.py [--out runs/ego_motion_long] [--budget 1800]
        [--every 100] [--set train.ema_decay=null ...] [--evaluate-only]
        [--height 64 --width 208 --width-mult 0.25 --scenes 10 --frames 60]

The world's size options (`vid2depth demo`'s) default to the demo's; its smoke test passes a tiny
world and `--set train.max_steps=2`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from vid2depth.demo.pipeline import (  # noqa: E402
    MAX_DEPTH, DemoSettings, Experiment, add_world_arguments, experiment_config, held_out_frames, mean_motion_snippets,
    world_dataset, world_settings,
)
from vid2depth.config import Config  # noqa: E402
from vid2depth.eval.depth import evaluate_depth_arrays  # noqa: E402
from vid2depth.data.augment import rotate_cameras  # noqa: E402
from vid2depth.geometry.camera import scale_intrinsics  # noqa: E402
from vid2depth.geometry.pose import mat_to_pose_vec, pose_vec_to_mat  # noqa: E402
from vid2depth.eval.infer import images_to_tensor, predict_depth, predict_snippet_motions, snippet_poses  # noqa: E402
from vid2depth.eval.pose import (  # noqa: E402
    ate_over_snippets, snippet_starts, translation_angle_deg, true_snippet_motions, vehicle_chord, vehicle_floors,
)
from vid2depth.models import build_models  # noqa: E402
from vid2depth.training.checkpoint import load_checkpoint  # noqa: E402
from vid2depth.training.trainer import train  # noqa: E402

SEQ_LENGTH = 3


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/ego_motion_long"))
    parser.add_argument("--budget", type=float, default=1800.0, help="training seconds (default 1800)")
    parser.add_argument("--every", type=int, default=100, help="steps between kept checkpoints")
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.FIELD=VALUE",
                        help="override a field of the demo's config (repeatable)")
    parser.add_argument("--evaluate-only", action="store_true", help="evaluate the checkpoints of an existing run")
    parser.add_argument("--motion-model", choices=("vehicle", "free"), default="vehicle",
                        help="the demo's ego-motion recipe (default: vehicle, the demo's; free: the paper's, "
                        "as the free-network rows of docs/findings.md)")
    add_world_arguments(parser)
    return parser.parse_args(argv)


def _networks(state: dict, weights: str) -> tuple[torch.nn.Module, torch.nn.Module, Config]:
    """The networks of a checkpoint: "eval" as validated (the average, if any), or "raw"."""
    config = Config.from_dict(state["config"])
    depth_net, pose_net = build_models(config.model)
    source = state["train_weights"] if weights == "raw" else state
    depth_net.load_state_dict(source["depth_net"])
    pose_net.load_state_dict(source["pose_net"])
    return depth_net.eval(), pose_net.eval(), config


def motion_errors(motions: np.ndarray, poses: np.ndarray) -> dict:
    """What the ATE is made of, over the first motion of every 3-frame snippet of a sequence.

    `motions`: `(S, 2, 4, 4)` predicted motions of the snippets (`predict_snippet_motions`);
    `poses`: `(N, 4, 4)` the sequence's ground truth.

    - ``direction_deg``: mean angle between the predicted and the true translation direction
      (the ATE aligns the scale of each snippet, so only directions and ratios are left);
    - ``lateral_bias``, ``vertical_bias``: mean predicted minus true sideways and downward
      component of the unit direction;
    - ``pitch_bias``: mean predicted minus true pitch (radians, small-angle), which tilts both the
      chord of `motion_model=vehicle` and the next step (docs/findings.md);
    - ``yaw_gain``: least-squares slope of the predicted yaw on the true yaw (1: turns learned
      at full size, 0: not at all);
    - ``step_ratio_bias``, ``step_ratio_rms``: mean and RMS over the snippets of
      `log(|t_2| / |t_1|)` predicted minus true, the ratio of a snippet's second step length to
      its first, the other thing the scale-aligned ATE charges (0: the steps in the true ratio).
    """
    predicted = motions[:, 0]
    true, true_second = true_snippet_motions(poses, SEQ_LENGTH)[:, :2].transpose(1, 0, 2, 3)
    unit = lambda t: t / np.linalg.norm(t, axis=-1, keepdims=True)  # noqa: E731
    d_pred, d_true = unit(predicted[:, :3, 3]), unit(true[:, :3, 3])
    log_ratio = lambda first, second: np.log(  # noqa: E731
        np.linalg.norm(second[:, :3, 3], axis=-1) / np.linalg.norm(first[:, :3, 3], axis=-1))
    ratio_error = log_ratio(motions[:, 0], motions[:, 1]) - log_ratio(true, true_second)
    yaw_pred, yaw_true = predicted[:, 0, 2], true[:, 0, 2]  # R[0, 2] = sin(yaw) for small pitch and roll
    pitch = lambda m: (m[:, 2, 1] - m[:, 1, 2]) / 2  # noqa: E731  (the rotation vector's x, small angles)
    yaw_true_c = yaw_true - yaw_true.mean()
    gain = float(((yaw_pred - yaw_pred.mean()) * yaw_true_c).sum() / max((yaw_true_c**2).sum(), 1e-12))
    return {"direction_deg": float(translation_angle_deg(predicted[:, :3, 3], true[:, :3, 3]).mean()),
            "lateral_bias": float((d_pred[:, 0] - d_true[:, 0]).mean()),
            "vertical_bias": float((d_pred[:, 1] - d_true[:, 1]).mean()),
            "pitch_bias": float((pitch(predicted) - pitch(true)).mean()),
            "yaw_gain": gain, "yaw_mean_pred": float(yaw_pred.mean()), "yaw_mean_true": float(yaw_true.mean()),
            "step_ratio_bias": float(ratio_error.mean()), "step_ratio_rms": float(np.sqrt((ratio_error**2).mean()))}


def with_true_step_ratio(motions: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """`motions` `(S, 2, 4, 4)` with each snippet's second translation rescaled so that the ratio
    of its length to the first's is the ground truth's (directions and rotations unchanged)."""
    length = np.linalg.norm(true_snippet_motions(poses, SEQ_LENGTH)[..., :3, 3], axis=-1)
    predicted = np.linalg.norm(motions[..., :3, 3], axis=-1)
    factor = (length[:, 1] / length[:, 0]) / (predicted[:, 1] / predicted[:, 0])
    out = motions.copy()
    out[:, 1, :3, 3] *= factor[:, None]
    return out


ROTATION_AXES = {"pitch": 0, "yaw": 1, "roll": 2}
"""The rotation components of a pose vector (`rx, ry, rz`, docs/conventions.md)."""


def with_true_rotation(motions: np.ndarray, poses: np.ndarray, axis: str) -> np.ndarray:
    """`motions` `(S, 2, 4, 4)` with one rotation component (`ROTATION_AXES`) of every motion
    replaced by the ground truth's, and each translation turned with its chord: the same length,
    the same offset from the chord, so that a vehicle-model prediction
    stays one. What the ATE would be if only that component were right."""
    true = true_snippet_motions(poses, SEQ_LENGTH)
    vec = mat_to_pose_vec(torch.from_numpy(motions.reshape(-1, 4, 4))).numpy()
    vec[:, 3 + ROTATION_AXES[axis]] = mat_to_pose_vec(torch.from_numpy(true.reshape(-1, 4, 4))).numpy()[:, 3 + ROTATION_AXES[axis]]
    out = pose_vec_to_mat(torch.from_numpy(vec)).numpy().reshape(motions.shape)
    t = motions[..., :3, 3]
    length = np.linalg.norm(t, axis=-1, keepdims=True)
    direction = vehicle_chord(out[..., :3, :3]) + (t / length - vehicle_chord(motions[..., :3, :3]))
    out[..., :3, 3] = length * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    return out


YAW_PROBE = 0.01
"""Radians of yaw that `yaw_response` adds between neighbouring frames (1.2 px at the demo's size)."""


@torch.no_grad()
def yaw_response(pose_net: torch.nn.Module, frames: np.ndarray, K: np.ndarray, height: int, width: int) -> float:
    """How much of a rotation added to the frames the pose network sees: the change of its
    predicted yaw when frame j of every snippet is turned by `j * YAW_PROBE` (so that each
    neighbour pair turns by `YAW_PROBE` more), divided by `YAW_PROBE`. 1: the network measures
    rotation from the frames; 0: its yaw ignores the image motion (and comes from elsewhere,
    e.g. the curve of the road it sees).
    """
    pose_net.eval()
    images = images_to_tensor(frames, height, width).double()
    # K is the sequence's, at the size it was stored; the network sees height x width.
    K_t = scale_intrinsics(torch.as_tensor(K, dtype=torch.float64), width / frames.shape[2], height / frames.shape[1])
    stacks = {sign: [] for sign in (-1.0, 1.0)}
    for start in snippet_starts(len(frames), SEQ_LENGTH):
        snippet = images[start:start + SEQ_LENGTH]
        for sign in stacks:
            angles = torch.tensor([[0.0, sign * j * YAW_PROBE, 0.0] for j in range(SEQ_LENGTH)], dtype=torch.float64)
            stacks[sign].append(rotate_cameras(snippet, K_t, angles).float().reshape(-1, height, width))
    device = next(pose_net.parameters()).device
    yaw = {sign: pose_net(torch.stack(batch).to(device))[:, :, 4].mean().item() for sign, batch in stacks.items()}
    return (yaw[1.0] - yaw[-1.0]) / (2 * YAW_PROBE)


def evaluate_run(run_dir: Path, data_root: Path) -> dict:
    frames, gts, sequences = held_out_frames(data_root)
    sequence = sequences[0]
    baseline = ate_over_snippets(sequence.poses, mean_motion_snippets(data_root, len(sequence.poses), SEQ_LENGTH))
    rows = []
    checkpoints = sorted((run_dir / "checkpoints").glob("step_*.pt")) + [run_dir / "checkpoints" / n for n in ("last.pt", "best.pt")]
    for path in checkpoints:
        state = load_checkpoint(path)
        for weights in ("eval", "raw") if "train_weights" in state else ("eval",):
            depth_net, pose_net, config = _networks(state, weights)
            height, width = config.data.height, config.data.width
            preds = predict_depth(depth_net, frames, height, width, progress=False)
            depth = evaluate_depth_arrays(list(gts), list(preds), (MAX_DEPTH,), crop=None)["caps"][f"{MAX_DEPTH:g}"]
            # The snippets' motions once, for the ATE and for what it is made of.
            starts = list(snippet_starts(len(sequence.frames), SEQ_LENGTH))
            motions = predict_snippet_motions(pose_net, sequence.frames, starts, SEQ_LENGTH, height, width)
            pose = ate_over_snippets(sequence.poses, snippet_poses(motions))
            # The same motions with each snippet's second step rescaled to the true ratio of its
            # step lengths: what the ATE would be if only the directions were left wrong.
            true_ratio = ate_over_snippets(sequence.poses, snippet_poses(with_true_step_ratio(motions, sequence.poses)))
            # And with one rotation component right at a time.
            true_rotation = {
                f"ate_true_{axis}": ate_over_snippets(
                    sequence.poses, snippet_poses(with_true_rotation(motions, sequence.poses, axis)))["ate_sfmlearner"]["mean"]
                for axis in ROTATION_AXES
            }
            rows.append({"checkpoint": path.name, "step": state["step"], "weights": weights,
                         "abs_rel": depth["abs_rel"], "ate": pose["ate_sfmlearner"]["mean"],
                         "ate_std": pose["ate_sfmlearner"]["std"], "ate_true_step_ratio": true_ratio["ate_sfmlearner"]["mean"],
                         **true_rotation,
                         **motion_errors(motions, sequence.poses),
                         "yaw_response": yaw_response(pose_net, sequence.frames, sequence.K, height, width)})
            print(json.dumps(rows[-1]), flush=True)
    return {"baseline_ate": baseline["ate_sfmlearner"]["mean"], "baseline_ate_std": baseline["ate_sfmlearner"]["std"],
            "vehicle_floors": vehicle_floors(sequence.poses, SEQ_LENGTH), "rows": rows}


def plot(result: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for weights, style in (("eval", "o-"), ("raw", "x--")):
        rows = [r for r in result["rows"] if r["weights"] == weights and r["checkpoint"].startswith("step_")]
        if not rows:
            continue
        label = "moving average" if weights == "eval" and any(r["weights"] == "raw" for r in result["rows"]) else "weights"
        label = "raw weights" if weights == "raw" else label
        axes[0].plot([r["step"] for r in rows], [r["ate"] for r in rows], style, label=label, markersize=3)
        axes[1].plot([r["step"] for r in rows], [r["abs_rel"] for r in rows], style, label=label, markersize=3)
    axes[0].axhline(result["baseline_ate"], color="k", linestyle=":", label="mean training motion")
    axes[0].axhline(0.6 * result["baseline_ate"], color="grey", linestyle=":", label="0.6 x baseline")
    axes[0].set(xlabel="step", ylabel="ATE (SfMLearner)", title="ego-motion, held-out test sequence", yscale="log")
    axes[1].set(xlabel="step", ylabel="Abs Rel", title="depth, held-out test scene")
    for axis in axes:
        axis.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> dict:
    args = _parse(sys.argv[1:] if argv is None else argv)
    # A wall-clock benchmark: without max_steps=None the demo's default of 700 steps would stop it first.
    settings = DemoSettings(out=args.out, motion_model=args.motion_model, max_steps=None, **world_settings(args)).resolved()
    data_root = world_dataset(settings, "street", "drive")
    run_dir = args.out / "run"
    if not args.evaluate_only:
        config = experiment_config(settings, Experiment(data_root, "street")).with_overrides(
            [f"train.time_budget_s={args.budget}", f"train.checkpoint_every={args.every}",
             "train.keep_step_checkpoints=true", "train.image_log_every=0", *args.set])
        started = time.monotonic()
        outcome = train(config, run_dir, resume=(run_dir / "checkpoints" / "last.pt").is_file())
        print(f"trained {outcome.step} steps in {time.monotonic() - started:.0f} s "
              f"(load average {os.getloadavg()[0]:.1f})", flush=True)
    result = evaluate_run(run_dir, data_root)
    (args.out / "ego_motion_long.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / "ego_motion_long.png")
    last = [r for r in result["rows"] if r["checkpoint"] == "last.pt" and r["weights"] == "eval"][0]
    print(f"last.pt: ATE {last['ate']:.4f} = {last['ate'] / result['baseline_ate']:.2f} x the mean-motion baseline "
          f"{result['baseline_ate']:.4f}; Abs Rel {last['abs_rel']:.3f}")
    return result


if __name__ == "__main__":
    main()
