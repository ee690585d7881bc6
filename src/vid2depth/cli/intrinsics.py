"""`vid2depth intrinsics --checkpoint X`: the camera a checkpoint learned, as K and fields of view.

A run with `--learn-intrinsics` stores the learned K of its training frame size (the average
over the validation split at the latest validation); a checkpoint trained on known intrinsics
reports the training data's instead, and says so. `--size HxW` gives K for frames resized to
that size, by the exact pixel-centre rule of `scale_intrinsics`.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path


def size_arg(text: str) -> tuple[int, int]:
    """`HxW`, two positive integers (height first, as every size in this project)."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match or min(int(match[1]), int(match[2])) < 1:
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH such as 128x416, got {text!r}")
    return int(match[1]), int(match[2])


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "intrinsics",
        help="print the camera intrinsics a checkpoint learned (train --learn-intrinsics)",
        description="Print the intrinsics K of a checkpoint's camera and its horizontal and vertical fields of "
        "view: the learned ones of a --learn-intrinsics run, else the training data's.",
    )
    parser.add_argument("--checkpoint", required=True, type=Path, help="checkpoint written by `vid2depth train`")
    parser.add_argument("--size", type=size_arg, metavar="HxW",
                        help="frame size to give K for, e.g. 720x1280 (default: the training frame size)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text (default: text)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from vid2depth.eval.infer import checkpoint_intrinsics
    from vid2depth.geometry.camera import fields_of_view, scale_intrinsics
    from vid2depth.training.checkpoint import load_checkpoint

    state = load_checkpoint(args.checkpoint)
    known = checkpoint_intrinsics(state)
    if known is None:
        raise ValueError(f"{args.checkpoint}: stores no intrinsics (a checkpoint older than stored intrinsics)")
    K_train, source = known
    if source != "learned" and state["config"]["model"].get("learn_intrinsics"):
        source = "training data (this run learns intrinsics, but had not validated yet when it saved)"
    train_size = (state["config"]["data"]["height"], state["config"]["data"]["width"])
    height, width = args.size or train_size
    K = scale_intrinsics(torch.from_numpy(K_train), width / train_size[1], height / train_size[0])
    hfov, vfov = (float(v) for v in fields_of_view(K, height, width))
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    if args.json:
        print(json.dumps({"checkpoint": str(args.checkpoint), "source": source, "height": height, "width": width,
                          "fx": fx, "fy": fy, "cx": cx, "cy": cy, "hfov_deg": hfov, "vfov_deg": vfov,
                          "K": K.tolist()}))
        return 0
    print(f"{args.checkpoint}: {source} intrinsics, for {height}x{width} frames "
          f"(trained at {train_size[0]}x{train_size[1]})")
    print(f"  fx {fx:.3f}  fy {fy:.3f}  cx {cx:.3f}  cy {cy:.3f}  (pixels, pixel centres at integers)")
    print(f"  field of view: {hfov:.2f} degrees horizontal, {vfov:.2f} vertical")
    print(f"  --intrinsics {fx:.6g},{fy:.6g},{cx:.6g},{cy:.6g}")
    return 0
