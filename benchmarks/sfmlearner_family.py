"""SfmLearner-Pytorch on the eval family, scored as `benchmarks/transfer.py` scores our recipes
(issue #36, item 4: "beat SfmLearner-Pytorch's at equal wall-clock").

Not part of `make bench`, and nothing of SfmLearner-Pytorch is in this repository: give a clone
of https://github.com/ClementPinard/SfmLearner-Pytorch (`--sfmlearner`) and a Python that has its
requirements (`--python`; its `utils.py` needs matplotlib < 3.9). It

1. writes (once) the family's training worlds (`transfer.family_world`, the same folders as the
   benchmark's runs) in SfmLearner's "sequential" format, one folder per scene with its frames
   and `cam.txt`; the frames are the very pixels our trainer reads (the middle frame of each
   prepared 3-frame strip, and the strip's ends for the first and the last frame), saved as JPEG
   at quality 100 without chroma subsampling (its loader reads `*.jpg`);
2. trains, for each seed, `train.py` with its defaults (no explainability mask, smoothness 0.1, lr 2e-4, batch
   4) but `--epoch-size 100` (a checkpoint every 100 steps) for `--budget` seconds of wall clock,
   `OMP_NUM_THREADS` = cores / `--jobs`, `--jobs` at a time, then stops it (its logger needs a
   terminal: it runs on a pseudo-terminal);
3. scores its last checkpoints on the test scene of every test world exactly as `transfer.py`
   scores ours: Abs Rel (80 m cap, median-scaled per image) against a constant depth map's, and
   the 3-frame snippet ATE against the training worlds' constant motion
   (`transfer.baselines`). Its pose network sees the middle frame as its target and returns
   `T_ref<-tgt` for the frames before and after (its `test_pose.py`);
   `snippet_poses_from_target_motions` turns those into poses in each snippet's first frame.

Writes OUT/sfmlearner/seedS/ (its run), OUT/sfmlearner/result.json and OUT/sfmlearner/sfmlearner.md.

    .venv/bin/python benchmarks/sfmlearner_family.py --sfmlearner ~/SfmLearner-Pytorch \\
        --python ~/sfm-venv/bin/python --budget 1100 --seeds 0,1,2 [--out runs/transfer] [--jobs 2]
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import json
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import transfer  # noqa: E402

from vid2depth.demo import pipeline  # noqa: E402
from vid2depth.eval.depth import evaluate_depth_arrays  # noqa: E402
from vid2depth.eval.pose import ate_over_snippets, snippet_starts  # noqa: E402
from vid2depth.fileio import atomic_write  # noqa: E402
from vid2depth.precision import cpu_description  # noqa: E402

EPOCH_SIZE = 100
"""Steps per SfmLearner epoch: it saves its checkpoints at the end of each."""


def _write(path: Path, text: str) -> None:
    atomic_write(path, lambda handle: handle.write(text.encode()))


def write_sequential(out: Path, roots: list[Path]) -> dict[str, list[str]]:
    """The training and validation scenes of the prepared folders `roots` in SfmLearner's
    "sequential" format under `out` (module doc, step 1); returns the scene names per split."""
    out.mkdir(parents=True, exist_ok=True)
    splits: dict[str, list[str]] = {"train": [], "val": []}
    for root in roots:
        for split, names in splits.items():
            lines = (root / f"{split}.txt").read_text().split("\n")
            scenes = sorted({line.split()[0] for line in lines if line.strip()})
            for scene in scenes:
                examples = sorted((root / scene).glob("*.jpg"))
                if not examples:
                    raise FileNotFoundError(f"{root / scene}: no prepared examples (*.jpg)")
                middles = [int(path.stem) for path in examples]
                if middles != list(range(middles[0], middles[0] + len(middles))):
                    # Each strip's middle frame is a frame of the scene only for neighbours 1 apart.
                    raise ValueError(f"{root / scene}: the examples are not consecutive frames ({examples[0].name} ...)")
                strips = [np.asarray(Image.open(path).convert("RGB")) for path in examples]
                width = strips[0].shape[1] // 3
                frames = [strips[0][:, :width], *(s[:, width : 2 * width] for s in strips), strips[-1][:, 2 * width :]]
                folder = out / f"{root.name}_{scene}"
                folder.mkdir(exist_ok=True)
                for index, frame in enumerate(frames):
                    Image.fromarray(frame).save(folder / f"{index:07d}.jpg", quality=100, subsampling=0)
                K = np.loadtxt(examples[0].with_name(f"{examples[0].stem}_cam.txt"), delimiter=",").reshape(3, 3)
                np.savetxt(folder / "cam.txt", K)
                names.append(folder.name)
    for split, names in splits.items():
        (out / f"{split}.txt").write_text("".join(f"{name}\n" for name in names))
    return splits


def snippet_poses_from_target_motions(T_ref_tgt: np.ndarray) -> np.ndarray:
    """`(S, 2, 4, 4)` motions `T_ref<-tgt` of a 3-frame snippet's first and last frame from its
    middle one (SfmLearner's pose network) -> `(S, 3, 4, 4)` the frames' poses in the snippet's
    first frame, `T_0<-k = T_0<-tgt (T_k<-tgt)^-1` (as `vid2depth.eval.infer.snippet_poses`)."""
    to_first = T_ref_tgt[:, 0]
    middle = np.broadcast_to(np.eye(4), to_first.shape)
    k_from_tgt = np.stack([to_first, middle, T_ref_tgt[:, 1]], axis=1)  # (S, 3, 4, 4)
    return to_first[:, None] @ np.linalg.inv(k_from_tgt)


def train(args: argparse.Namespace, data: Path, seed: int) -> dict:
    """SfmLearner's train.py for `args.budget` seconds (module doc, step 2); returns its steps,
    seconds and checkpoint folder."""
    run = args.out / "sfmlearner" / f"seed{seed}"
    done = run / "trained.json"
    if done.is_file():
        return json.loads(done.read_text())
    run.mkdir(parents=True, exist_ok=True)
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    command = [args.python, str(args.sfmlearner / "train.py"), str(data), "--epochs", "100000",
               "--epoch-size", str(EPOCH_SIZE), "-j", "1", "--seed", str(seed)]
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))
    started = time.monotonic()
    with open(run / "train.log", "wb") as log:
        process = subprocess.Popen(command, cwd=run, env=env, stdin=follower, stdout=follower, stderr=follower,
                                   start_new_session=True)
        os.close(follower)
        while process.poll() is None and time.monotonic() - started < args.budget:
            ready, _, _ = select.select([leader], [], [], 1.0)
            if ready:
                try:
                    log.write(os.read(leader, 65536))
                except OSError:  # the terminal closed: the process is ending
                    try:
                        process.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        pass
                    break
        stopped = process.poll() is None
        if stopped:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait(timeout=60)
    os.close(leader)
    seconds = time.monotonic() - started
    if not stopped and process.returncode != 0:
        raise RuntimeError(f"{run / 'train.log'}: SfmLearner's train.py failed (exit {process.returncode}) "
                           f"after {seconds:.0f} s")
    checkpoints = sorted(run.glob("checkpoints/*/*/exp_pose_checkpoint.pth.tar"))
    if not checkpoints:
        raise RuntimeError(f"{run / 'train.log'}: SfmLearner saved no checkpoint in {seconds:.0f} s")
    folder = checkpoints[-1].parent
    with open(folder / "progress_log_full.csv") as table:
        steps = sum(1 for _ in csv.reader(table)) - 1
    record = {"seed": seed, "steps": steps, "train_s": seconds, "threads": threads, "checkpoints": str(folder),
              "checkpointed_steps": EPOCH_SIZE * (steps // EPOCH_SIZE)}
    _write(done, json.dumps(record, indent=2))
    return record


def score(args: argparse.Namespace, record: dict, drives: dict, poses: dict, constant: dict, base: dict) -> dict:
    """Depth and ego-motion of one SfmLearner run on every test world (module doc, step 3);
    `drives`: per test world `pipeline.held_out_frames` of its root, read once for all runs."""
    import torch

    sys.path.insert(0, str(args.sfmlearner))
    import models  # SfmLearner-Pytorch's
    from inverse_warp import pose_vec2mat  # SfmLearner-Pytorch's

    folder = Path(record["checkpoints"])
    disp_net = models.DispNetS()
    disp_net.load_state_dict(torch.load(folder / "dispnet_checkpoint.pth.tar", map_location="cpu")["state_dict"])
    pose_net = models.PoseExpNet(nb_ref_imgs=2, output_exp=False)
    pose_net.load_state_dict(torch.load(folder / "exp_pose_checkpoint.pth.tar", map_location="cpu")["state_dict"],
                             strict=False)
    disp_net.eval()
    pose_net.eval()

    def tensor(frame: np.ndarray) -> torch.Tensor:  # its test scripts' input: (x / 255 - 0.5) / 0.5
        return (torch.from_numpy(np.asarray(frame, np.float32) / 255).permute(2, 0, 1)[None] - 0.5) / 0.5

    worlds = {}
    with torch.no_grad():
        for world, (frames, gts, sequences) in drives.items():
            preds = [1.0 / disp_net(tensor(frame))[0, 0].numpy() for frame in frames]
            depth = evaluate_depth_arrays(list(gts), preds, (pipeline.MAX_DEPTH,), crop=None)["caps"][transfer.CAP]
            drive = sequences[0].frames
            motions = []
            for start in snippet_starts(len(drive), transfer.SEQ_LENGTH):
                out = pose_net(tensor(drive[start + 1]), [tensor(drive[start]), tensor(drive[start + 2])])
                vectors = (out[1] if isinstance(out, tuple) else out)[0]  # (2, 6)
                T = np.tile(np.eye(4), (2, 1, 1))
                T[:, :3, :4] = pose_vec2mat(vectors, rotation_mode="euler").numpy().astype(np.float64)
                motions.append(T)
            snippets = snippet_poses_from_target_motions(np.stack(motions))
            ate = ate_over_snippets(poses[world], snippets)["ate_sfmlearner"]["mean"]
            worlds[str(world)] = {
                "abs_rel": depth["abs_rel"], "a1": depth["a1"],
                "abs_rel_ratio": depth["abs_rel"] / constant[str(world)]["abs_rel"],
                "ate": ate, "ate_ratio": ate / base[str(world)]["train_motion"],
                "ate_own_ratio": ate / base[str(world)]["own_motion"],
            }
    return {**record, "test": worlds, "mean": transfer.world_means(worlds)}


def table(results: list[dict], args: argparse.Namespace) -> str:
    """The markdown of OUT/sfmlearner/sfmlearner.md: one row per seed and their mean ± std."""
    names = ("abs_rel", "abs_rel_ratio", "a1", "ate_ratio", "ate_own_ratio")
    lines = [
        "# SfmLearner-Pytorch on the eval family",
        "",
        f"Trained on the family's worlds {','.join(map(str, args.train_worlds))}, tested on "
        f"{','.join(map(str, args.test_worlds))}; {args.budget:g} s of wall clock a run on {cpu_description()}, "
        f"{args.jobs} run(s) side by side, scored as benchmarks/transfer.py scores ours "
        "(benchmarks/sfmlearner_family.py).",
        "",
        "| Seed | Steps | Train s | Abs Rel | Abs Rel ÷ constant depth | δ<1.25 | ATE ÷ constant motion | ATE ÷ own mean motion |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        m = r["mean"]
        lines.append(f"| {r['seed']} | {r['steps']} | {r['train_s']:.0f} | " + " | ".join(f"{m[n]:.3f}" for n in names) + " |")
    if len(results) > 1:
        spreads = [transfer._pm(transfer.mean_std([r["mean"][n] for r in results]), 3) for n in names]
        lines.append("| mean ± std | | | " + " | ".join(spreads) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sfmlearner", type=Path, required=True, help="a clone of ClementPinard/SfmLearner-Pytorch")
    parser.add_argument("--python", default=sys.executable, help="a Python with its requirements (default: this one)")
    parser.add_argument("--budget", type=float, required=True, help="seconds of wall clock per run")
    parser.add_argument("--seeds", default="0,1,2", help="its --seed values (default 0,1,2)")
    parser.add_argument("--out", type=Path, default=Path("runs/transfer"), help="transfer.py's --out (default runs/transfer)")
    parser.add_argument("--train-worlds", default="0,1,2", help="the family's training worlds (default 0,1,2)")
    parser.add_argument("--test-worlds", default="10,11,12", help="the family's test worlds (default 10,11,12)")
    parser.add_argument("--jobs", type=int, default=2, help="runs side by side (default 2)")
    args = parser.parse_args(argv)
    if not (args.sfmlearner / "train.py").is_file() or not (args.sfmlearner / "models" / "PoseExpNet.py").is_file():
        parser.error(f"--sfmlearner {args.sfmlearner}: not a clone of SfmLearner-Pytorch (no train.py, models/PoseExpNet.py)")
    if not args.budget > 0:
        parser.error(f"--budget must be > 0 seconds, got {args.budget}")
    args.seeds = [int(s) for s in args.seeds.split(",")]
    bench = transfer._parse(["--out", str(args.out), "--steps", "1", "--train-on", "family", "--jobs", str(args.jobs),
                             "--train-worlds", args.train_worlds, "--test-worlds", args.test_worlds])
    args.train_worlds, args.test_worlds = bench.train_worlds, bench.test_worlds
    settings = transfer.demo_settings(bench)
    train_roots = [transfer.family_world(settings, w, "train", bench.scenes) for w in bench.train_worlds]
    test_roots = {w: transfer.family_world(settings, w, "test", 1) for w in bench.test_worlds}
    data = args.out / "sfmlearner" / f"data_{'-'.join(map(str, bench.train_worlds))}"
    if not (data / "train.txt").is_file():
        write_sequential(data, train_roots)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        records = list(pool.map(lambda seed: train(args, data, seed), args.seeds))
    poses, constant = transfer.read_test_drives(test_roots)
    base = transfer.baselines(train_roots, poses)
    drives = {world: pipeline.held_out_frames(root) for world, root in test_roots.items()}
    results = [score(args, record, drives, poses, constant, base) for record in records]
    transfer._write_json(args.out / "sfmlearner" / "result.json", results)
    text = table(results, args)
    _write(args.out / "sfmlearner" / "sfmlearner.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
