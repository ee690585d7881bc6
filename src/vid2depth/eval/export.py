"""Export of both networks to ONNX, with a dynamic batch dimension.

- ``depth_net.onnx``: input ``image`` `(B, 3, H, W)` RGB in [0, 1]; output ``depth``
  `(B, 1, H, W)`, the full-resolution depth ``1 / disp`` (up to scale). Only the finest of the
  four disparity heads is exported: the coarser ones serve the training losses.
- ``pose_net.onnx``: input ``frames`` `(B, 3N, H, W)`, the N frames stacked on channels in
  sequence order; output ``egomotion`` `(B, N-1, 6)`, vector k = ``T_k_{k+1}`` as
  ``(tx, ty, tz, rx, ry, rz)`` with ``R = Rx Ry Rz`` (docs/conventions.md).

H and W are fixed to the training size: the networks' skip connections resize to whatever
size they meet, so other sizes work in PyTorch, but the exported graph bakes the resize sizes in.
"""

from __future__ import annotations

import copy
import json
import warnings
from pathlib import Path

import torch
from torch import nn

from vid2depth.models import disp_to_depth

ONNX_OPSET = 17
DEPTH_FILE = "depth_net.onnx"
POSE_FILE = "pose_net.onnx"
METADATA_FILE = "onnx_models.json"


class DepthOutput(nn.Module):
    """Wraps a depth network so that it returns only the full-resolution depth `(B, 1, H, W)`."""

    def __init__(self, depth_net: nn.Module) -> None:
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return disp_to_depth(self.depth_net(image)[0])


def _export(module: nn.Module, example: torch.Tensor, path: Path, input_name: str, output_name: str) -> None:
    with warnings.catch_warnings():
        # The tracer warns that shape comparisons become constants: intended, H and W are fixed.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        _export_traced(module, example, path, input_name, output_name)


def _export_traced(module: nn.Module, example: torch.Tensor, path: Path, input_name: str, output_name: str) -> None:
    torch.onnx.export(
        module,
        (example,),
        str(path),
        input_names=[input_name],
        output_names=[output_name],
        dynamic_axes={input_name: {0: "batch"}, output_name: {0: "batch"}},
        opset_version=ONNX_OPSET,
        dynamo=False,  # the legacy exporter: fast, offline, and dynamic_axes is all we need
    )


def export_onnx(
    depth_net: nn.Module, pose_net: nn.Module, out_dir: str | Path, height: int, width: int, num_frames: int
) -> dict[str, Path]:
    """Export both networks (in eval mode, on the CPU) to `out_dir`.

    Returns:
        ``{"depth": path, "pose": path, "metadata": path}``; the metadata JSON records the input
        size, frame count and tensor names.
    """
    import onnx

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Copies, so that the caller's networks keep their device and train/eval mode.
    depth_net = copy.deepcopy(depth_net).to("cpu").eval()
    pose_net = copy.deepcopy(pose_net).to("cpu").eval()
    paths = {"depth": out_dir / DEPTH_FILE, "pose": out_dir / POSE_FILE, "metadata": out_dir / METADATA_FILE}
    with torch.no_grad():
        _export(DepthOutput(depth_net), torch.rand(1, 3, height, width), paths["depth"], "image", "depth")
        _export(pose_net, torch.rand(1, 3 * num_frames, height, width), paths["pose"], "frames", "egomotion")
    for key in ("depth", "pose"):
        onnx.checker.check_model(str(paths[key]))
    metadata = {
        "height": height,
        "width": width,
        "num_frames": num_frames,
        "depth": {"file": DEPTH_FILE, "input": "image", "output": "depth", "input_range": [0.0, 1.0]},
        "pose": {"file": POSE_FILE, "input": "frames", "output": "egomotion", "vector": "tx ty tz rx ry rz"},
    }
    paths["metadata"].write_text(json.dumps(metadata, indent=2) + "\n")
    return paths
