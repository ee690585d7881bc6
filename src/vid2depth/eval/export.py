"""Export of both networks to ONNX, with a dynamic batch dimension.

- ``depth_net.onnx``: input ``image`` `(B, 3, H, W)` RGB in [0, 1]; output ``depth``
  `(B, 1, H, W)`, the full-resolution depth ``1 / disp`` (up to scale). Only the finest of the
  four disparity heads is exported: the coarser ones serve the training losses.
- ``pose_net.onnx``: input ``frames`` `(B, 3N, H, W)`, the N frames stacked on channels in
  sequence order; output ``egomotion`` `(B, N-1, 6)`, vector k = ``T_k_{k+1}`` as
  ``(tx, ty, tz, rx, ry, rz)`` with ``R = Rx Ry Rz`` (docs/conventions.md).

H and W are fixed to the training size: the networks' skip connections resize to whatever
size they meet, so other sizes work in PyTorch, but the exported graph bakes the resize sizes in.

With `quantize_depth_int8`, ``depth_net_int8.onnx`` is the depth model statically quantized
by ONNX Runtime (8-bit activations and per-channel 8-bit weights, QDQ format), calibrated on
real frames: faster on CPUs with 8-bit dot-product units (VNNI, AMX), same inputs and outputs.
The disparity heads, the depth output and the transposed convs stay float32 (`FLOAT_NODES`,
`FLOAT_OPS`).
The ego-motion network is not quantized: it costs a few milliseconds per snippet in float32.
"""

from __future__ import annotations

import copy
import json
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vid2depth.models import disp_to_depth

ONNX_OPSET = 17
DEPTH_FILE = "depth_net.onnx"
POSE_FILE = "pose_net.onnx"
METADATA_FILE = "onnx_models.json"
INT8_DEPTH_FILE = "depth_net_int8.onnx"
CALIBRATION_FRAMES = 16
"""Frames rendered from the synthetic world to calibrate the int8 model when none are given."""
MAX_CALIBRATION_FRAMES = 64
"""More frames given are subsampled evenly to this many (calibration runs the fp32 model on each)."""
FLOAT_NODES = ("/depth_net/heads.", "/Reciprocal", "/Mul")
"""Prefixes of the exported depth graph's node names that int8 export leaves in float32: the four
disparity heads (conv, sigmoid, scale, offset) and `DepthOutput`'s `1 / disp`. Depth is the
reciprocal of disparity, so one 8-bit step of a disparity map spanning (0.01, 10) can move a
far point's depth by tens of percent; quantizing them cost +2.7 % Abs Rel against float32 on the demo's
test scene (docs/findings.md, "Precision and speed"), leaving them in float32 +0.01 %. They are one-channel convs,
about 8 % of the int8 model's time at 128x416."""
FLOAT_OPS = ("ConvTranspose",)
"""Operators that int8 export leaves in float32. ONNX Runtime's CPU provider has no 8-bit
transposed conv: quantized, it dequantizes the weights on every run and computes in float anyway,
so leaving them float is both faster (about 5 % of the int8 model's time at 128x416) and exact."""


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
    depth_net: nn.Module,
    pose_net: nn.Module,
    out_dir: str | Path,
    height: int,
    width: int,
    num_frames: int,
    int8_calibration: np.ndarray | None = None,
) -> dict[str, Path]:
    """Export both networks (in eval mode, on the CPU) to `out_dir`.

    Args:
        int8_calibration: frames `(N, 3, height, width)` float32 in [0, 1]; when given, also
            write the int8 depth model (`quantize_depth_int8`) calibrated on them.
    Returns:
        ``{"depth": path, "pose": path, "metadata": path}`` and ``"depth_int8"`` with
        calibration frames; the metadata JSON records the input size, frame count and tensor names.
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
    if int8_calibration is not None:
        paths["depth_int8"] = quantize_depth_int8(paths["depth"], out_dir / INT8_DEPTH_FILE, int8_calibration)
        metadata["depth_int8"] = {
            **metadata["depth"],
            "file": INT8_DEPTH_FILE,
            "quantization": "static, uint8 activations, per-channel int8 weights, QDQ; disparity heads and transposed convs float32",
            "calibration_frames": min(len(int8_calibration), MAX_CALIBRATION_FRAMES),
        }
    paths["metadata"].write_text(json.dumps(metadata, indent=2) + "\n")
    return paths


def synthetic_calibration_frames(height: int, width: int, num_frames: int = CALIBRATION_FRAMES) -> np.ndarray:
    """RGB uint8 frames `(num_frames, height, width, 3)`: half a street drive, half a park walk."""
    from vid2depth.data.synthetic import SynthSettings, render_sequence

    street = num_frames - num_frames // 2
    parts = [
        render_sequence(SynthSettings("street", "drive", height, width), street, seed=0).frames,
        render_sequence(SynthSettings("park", "handheld", height, width), num_frames - street, seed=1).frames,
    ]
    return np.concatenate([p for p in parts if len(p)])


def quantize_depth_int8(fp32_model: str | Path, out_path: str | Path, calibration: np.ndarray) -> Path:
    """Statically quantize an exported depth model with ONNX Runtime, calibrated on frames.

    Args:
        fp32_model: ``depth_net.onnx`` written by `export_onnx`.
        calibration: `(N, 3, H, W)` float32 in [0, 1] at the model's size; the activation ranges
            are the min-max over these frames.
    Returns:
        `out_path`; the model there has the fp32 model's input and output names and shapes.
    """
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if calibration.ndim != 4 or calibration.shape[1] != 3 or len(calibration) == 0:
        raise ValueError(f"calibration frames must be (N, 3, H, W) with N >= 1, got {calibration.shape}")
    if len(calibration) > MAX_CALIBRATION_FRAMES:
        calibration = calibration[np.linspace(0, len(calibration) - 1, MAX_CALIBRATION_FRAMES).round().astype(int)]

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self.items: Iterator[np.ndarray] = iter(calibration.astype(np.float32))

        def get_next(self) -> dict[str, np.ndarray] | None:
            frame = next(self.items, None)
            return None if frame is None else {"image": frame[None]}

    out_path = Path(out_path)
    prepared = out_path.with_suffix(".prepared.onnx")
    # The quantizer logs a warning per shape-arithmetic tensor it leaves in float (resize sizes).
    quant_logger = logging.getLogger()
    level = quant_logger.level
    quant_logger.setLevel(logging.ERROR)
    try:
        # Shape inference and graph clean-up first, as ONNX Runtime recommends before quantizing.
        quant_pre_process(str(fp32_model), str(prepared))
        float_nodes = [
            node.name for node in onnx.load(str(prepared)).graph.node
            if node.name.startswith(FLOAT_NODES) or node.op_type in FLOAT_OPS
        ]
        # Unsigned activations with signed per-channel weights: the fastest pair measured on x86
        # (signed activations there fall back to slow kernels).
        quantize_static(
            str(prepared),
            str(out_path),
            Frames(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=float_nodes,
        )
    finally:
        quant_logger.setLevel(level)
        prepared.unlink(missing_ok=True)
    _check_runs(out_path, calibration[:1])
    return out_path


def _check_runs(path: Path, image: np.ndarray) -> None:
    """Load a depth model in ONNX Runtime and run it once: positive, finite depth of the input's size."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    depth = session.run(None, {"image": image.astype(np.float32)})[0]
    if depth.shape != (len(image), 1, *image.shape[2:]) or not np.all(np.isfinite(depth) & (depth > 0)):
        raise RuntimeError(f"{path}: the quantized model runs but gives invalid depth (shape {depth.shape})")
