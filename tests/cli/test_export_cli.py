import json

import numpy as np
import pytest
import torch

from eval_cli_checkpoint import HEIGHT, WIDTH, write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import main
from vid2depth.models import disp_to_depth
from vid2depth.training.checkpoint import load_models

ort = pytest.importorskip("onnxruntime")


RELATIVE = {"learn_intrinsics": True, "focal_relative_motion": True, "intrinsics_head": "features", "square_pixels": False}


VEHICLE_MODEL = {"motion_model": "vehicle", "constant_speed": True, "travel_offset": "vertical", "learn_mount": True,
                 "mount_axes": "vertical"}
"""The model fields of `vid2depth.config.VEHICLE` (checked against it below)."""


def test_vehicle_model_is_the_recipes():
    from vid2depth.config import VEHICLE, Config

    recipe = Config().with_overrides(VEHICLE).model
    assert recipe.pose_input == "affine_flow"
    assert {field: getattr(recipe, field) for field in VEHICLE_MODEL} == VEHICLE_MODEL


# Each affine-flow input costs ~15-30 s of tracing (thousands of ops): the two recipes that read
# one (hand-held: refined, free motion; vehicle: plain, with its motion model) export it; the
# vehicle motion model's other variants change only the head and are exported over the stack.
@pytest.mark.parametrize("pose_input, model", [
    ("stack", None),
    ("refined_affine_flow", None),  # the hand-held recipe's input
    ("affine_flow", VEHICLE_MODEL),  # the vehicle recipe's network
    # The vehicle's motion model: its translation from the rotation, and its priors one by one.
    ("stack", {"motion_model": "vehicle"}),
    ("stack", {"motion_model": "vehicle", "constant_speed": True}),
    ("stack", {"motion_model": "vehicle", "constant_speed": True, "travel_offset": "vertical"}),
    ("stack", {"motion_model": "vehicle", "travel_offset": "vertical", "learn_mount": True}),
    # The motions through the learned camera (focal_relative): the intrinsics head is in the graph.
    ("stack", RELATIVE), ("stack", {**RELATIVE, "intrinsics_head": "global", "square_pixels": True}),
])
def test_export_matches_pytorch(tmp_path, pose_input, model):
    ckpt = write_tiny_checkpoint(tmp_path / "tiny.pt", pose_input=pose_input, model=model)
    assert main(["export", "--checkpoint", str(ckpt), "--onnx", str(tmp_path / "onnx")]) == 0
    meta = json.loads((tmp_path / "onnx" / "onnx_models.json").read_text())
    assert (meta["height"], meta["width"], meta["num_frames"]) == (HEIGHT, WIDTH, 3)
    depth_net, pose_net, _ = load_models(ckpt, "cpu")
    depth_session = ort.InferenceSession(str(tmp_path / "onnx" / "depth_net.onnx"), providers=["CPUExecutionProvider"])
    pose_session = ort.InferenceSession(str(tmp_path / "onnx" / "pose_net.onnx"), providers=["CPUExecutionProvider"])
    torch.manual_seed(1)
    for batch in (1, 3):  # the batch dimension is dynamic
        image = torch.rand(batch, 3, HEIGHT, WIDTH)
        stack = torch.rand(batch, 9, HEIGHT, WIDTH)
        with torch.no_grad():
            want_depth = disp_to_depth(depth_net(image)[0]).numpy()
            want_pose = pose_net(stack).numpy()
        (got_depth,) = depth_session.run(["depth"], {"image": image.numpy()})
        (got_pose,) = pose_session.run(["egomotion"], {"frames": stack.numpy()})
        assert got_depth.shape == (batch, 1, HEIGHT, WIDTH) and got_pose.shape == (batch, 2, 6)
        np.testing.assert_allclose(got_depth, want_depth, atol=1e-4, rtol=1e-4)
        np.testing.assert_allclose(got_pose, want_pose, atol=1e-4)


def test_export_missing_checkpoint(tmp_path, capsys):
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--onnx", str(tmp_path / "o")]) == 2
    assert "none.pt" in capsys.readouterr().err


def _int8_depth(path, image: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run(["depth"], {"image": image})[0]


@pytest.mark.parametrize("calibration", ["folder", "synthetic"])
def test_export_int8(tmp_path, calibration):
    import onnx
    from PIL import Image

    ckpt = write_tiny_checkpoint(tmp_path / "tiny.pt")
    args = ["export", "--checkpoint", str(ckpt), "--onnx", str(tmp_path / "onnx"), "--int8"]
    if calibration == "folder":
        rng = np.random.default_rng(0)
        (tmp_path / "frames").mkdir()
        for k in range(4):  # larger than the model: resized as `infer` resizes
            Image.fromarray(rng.integers(0, 256, (2 * HEIGHT, 2 * WIDTH, 3), dtype=np.uint8)).save(tmp_path / "frames" / f"{k}.png")
        args += ["--calibration", str(tmp_path / "frames")]
    assert main(args) == 0
    out = tmp_path / "onnx"
    meta = json.loads((out / "onnx_models.json").read_text())
    assert meta["depth_int8"]["file"] == "depth_net_int8.onnx"
    assert meta["depth_int8"]["calibration_frames"] == (4 if calibration == "folder" else 16)
    assert sorted(p.name for p in out.iterdir()) == ["depth_net.onnx", "depth_net_int8.onnx", "onnx_models.json", "pose_net.onnx"]
    nodes = onnx.load(str(out / "depth_net_int8.onnx")).graph.node
    assert {"QuantizeLinear", "DequantizeLinear"} <= {node.op_type for node in nodes}  # really quantized
    # The disparity heads, 1 / disp and the transposed convs stay float32: their weights and the
    # heads' outputs pass no Q/DQ pair.
    dequantized = {output for node in nodes if node.op_type == "DequantizeLinear" for output in node.output}
    upconvs = [node.input[1] in dequantized for node in nodes if node.op_type == "ConvTranspose"]
    assert len(upconvs) == 7 and not any(upconvs)
    convs = {node.name: node.input[1] in dequantized for node in nodes if node.op_type == "Conv"}
    heads = [name for name in convs if name.startswith("/depth_net/heads.")]
    assert len(heads) == 4 and not any(convs[name] for name in heads)
    assert all(convs[name] for name in convs if name not in heads)
    final = [node for node in nodes if node.name.startswith(("/depth_net/heads.3/", "/Reciprocal", "/Mul"))]
    assert len(final) >= 5 and not any(set(node.input) & dequantized for node in final[1:])
    image = np.random.default_rng(1).random((2, 3, HEIGHT, WIDTH), dtype=np.float32)
    want = ort.InferenceSession(str(out / "depth_net.onnx"), providers=["CPUExecutionProvider"]).run(["depth"], {"image": image})[0]
    got = _int8_depth(out / "depth_net_int8.onnx", image)
    assert got.shape == want.shape and not np.array_equal(got, want)
    # 8-bit activations of random weights: close on the whole, not exact. The median relative
    # error over checkpoint seeds 0-5, folder / synthetic calibration, on an AVX2 CPU without VNNI
    # (ONNX Runtime's u8s8 kernels there; AMD EPYC Zen 3): 0.021/0.020, 0.020/0.021, 0.003/0.003,
    # 0.031/0.021, 0.003/0.002, 0.017/0.016; this seed (0) is 2.4x inside the bound, the worst 1.6x.
    assert np.median(np.abs(got - want) / want) < 0.05


def test_export_int8_bad_calibration(tmp_path, capsys):
    ckpt = write_tiny_checkpoint(tmp_path / "tiny.pt")
    args = ["export", "--checkpoint", str(ckpt), "--onnx", str(tmp_path / "onnx")]
    assert main([*args, "--int8", "--calibration", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    assert not (tmp_path / "onnx").exists()  # checked before anything is written
    assert main([*args, "--calibration", str(tmp_path)]) == 2
    assert "--int8" in capsys.readouterr().err
