import json

import numpy as np
import pytest
import torch

from eval_cli_checkpoint import HEIGHT, WIDTH, write_tiny_checkpoint, one_thread  # noqa: F401 (autouse fixture)
from vid2depth.cli import main
from vid2depth.models import disp_to_depth
from vid2depth.training.checkpoint import load_models

ort = pytest.importorskip("onnxruntime")


def test_export_matches_pytorch(tmp_path):
    ckpt = write_tiny_checkpoint(tmp_path / "tiny.pt")
    assert main(["export", "--checkpoint", str(ckpt), "--onnx", str(tmp_path / "onnx")]) == 0
    meta = json.loads((tmp_path / "onnx" / "onnx_models.json").read_text())
    assert (meta["height"], meta["width"], meta["num_frames"]) == (HEIGHT, WIDTH, 3)
    depth_net, pose_net, _ = load_models(ckpt, "cpu")
    torch.manual_seed(1)
    for batch in (1, 3):  # the batch dimension is dynamic
        image = torch.rand(batch, 3, HEIGHT, WIDTH)
        stack = torch.rand(batch, 9, HEIGHT, WIDTH)
        with torch.no_grad():
            want_depth = disp_to_depth(depth_net(image)[0]).numpy()
            want_pose = pose_net(stack).numpy()
        session = ort.InferenceSession(str(tmp_path / "onnx" / "depth_net.onnx"), providers=["CPUExecutionProvider"])
        (got_depth,) = session.run(["depth"], {"image": image.numpy()})
        session = ort.InferenceSession(str(tmp_path / "onnx" / "pose_net.onnx"), providers=["CPUExecutionProvider"])
        (got_pose,) = session.run(["egomotion"], {"frames": stack.numpy()})
        assert got_depth.shape == (batch, 1, HEIGHT, WIDTH) and got_pose.shape == (batch, 2, 6)
        np.testing.assert_allclose(got_depth, want_depth, atol=1e-4, rtol=1e-4)
        np.testing.assert_allclose(got_pose, want_pose, atol=1e-4)


def test_export_missing_checkpoint(tmp_path, capsys):
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--onnx", str(tmp_path / "o")]) == 2
    assert "none.pt" in capsys.readouterr().err
