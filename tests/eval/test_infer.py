import numpy as np
import pytest
import torch
from torch import nn

from vid2depth.eval.infer import (
    frame_intrinsics,
    images_to_tensor,
    load_frames,
    point_cloud,
    predict_depth,
    predict_snippet_motions,
    predict_trajectory,
    snippet_poses,
)
from vid2depth.eval.visualize import write_video
from vid2depth.geometry.camera import make_intrinsics


class FrameIndexPose(nn.Module):
    """Reads the frame index k off constant frames (value k / 255); motion k is tz = k, tx = 1."""

    def forward(self, stack):
        index = torch.round(stack[:, 0::3].mean(dim=(2, 3)) * 255)  # (B, L)
        out = torch.zeros(stack.shape[0], index.shape[1] - 1, 6)
        out[..., 0] = index[:, 1:] - index[:, :-1]  # 1 when the frames are consecutive
        out[..., 2] = index[:, :-1]
        return out


class ConstantDisp(nn.Module):
    def forward(self, image):
        return [torch.full_like(image[:, :1], 0.25)]


def constant_frames(n, height=10, width=14):
    return [np.full((height, width, 3), k, dtype=np.uint8) for k in range(n)]


class TestPrediction:
    def test_images_to_tensor(self):
        t = images_to_tensor(constant_frames(2, 20, 28), 10, 14)
        assert t.shape == (2, 3, 10, 14)
        assert torch.allclose(t[1], torch.full_like(t[1], 1 / 255))
        with pytest.raises(ValueError, match=r"image 0 must be \(H, W, 3\) uint8"):
            images_to_tensor(np.zeros((2, 5, 5)), 4, 4)
        with pytest.raises(ValueError, match="uint8"):
            images_to_tensor(np.zeros((1, 5, 5, 3), np.float32), 4, 4)

    def test_predict_depth(self):
        depth = predict_depth(ConstantDisp(), constant_frames(5), 8, 12, "cpu", batch_size=2)
        assert depth.shape == (5, 8, 12)
        np.testing.assert_allclose(depth, 4.0)

    @pytest.mark.parametrize("num_frames", [3, 6, 7, 8])
    def test_trajectory_covers_every_motion_once(self, num_frames):
        poses = predict_trajectory(FrameIndexPose(), constant_frames(num_frames), 3, 8, 12, "cpu", batch_size=2)
        expected_z = np.concatenate([[0], np.cumsum(np.arange(num_frames - 1))])
        np.testing.assert_allclose(poses[:, 2, 3], expected_z)
        np.testing.assert_allclose(poses[:, 0, 3], np.arange(num_frames))

    def test_five_frame_model(self):
        poses = predict_trajectory(FrameIndexPose(), constant_frames(9), 5, 8, 12, "cpu")
        np.testing.assert_allclose(poses[:, 0, 3], np.arange(9))

    def test_snippets(self):
        motions = predict_snippet_motions(FrameIndexPose(), constant_frames(5), [0, 1, 2], 3, 8, 12, "cpu")
        assert motions.shape == (3, 2, 4, 4)
        poses = snippet_poses(motions)
        assert poses.shape == (3, 3, 4, 4)
        np.testing.assert_allclose(poses[2, :, 2, 3], [0, 2, 5])  # snippet of frames 2, 3, 4

    def test_too_short(self):
        with pytest.raises(ValueError, match="no snippet"):
            predict_trajectory(FrameIndexPose(), constant_frames(2), 3, 8, 12, "cpu")


class TestPointCloud:
    def test_backprojection(self):
        K = make_intrinsics(2.0, 2.0, 1.0, 0.5)
        depth = np.full((2, 3), 4.0)
        image = np.arange(18, dtype=np.uint8).reshape(2, 3, 3)
        points, colors = point_cloud(depth, image, K)
        # pixel (v=1, u=2): x = 4 (2 - 1) / 2 = 2, y = 4 (1 - 0.5) / 2 = 1
        np.testing.assert_allclose(points[5], [2.0, 1.0, 4.0])
        np.testing.assert_array_equal(colors[5], image[1, 2])

    def test_intrinsics_scaled_to_model_size(self):
        K = frame_intrinsics(20, 40, 10, 20, intrinsics=(30.0, 30.0, 19.5, 9.5))
        np.testing.assert_allclose(K.numpy(), [[15, 0, 9.5], [0, 15, 4.5], [0, 0, 1]])
        K = frame_intrinsics(20, 40, 10, 20, hfov_deg=90.0)
        assert K[0, 0].item() == pytest.approx(10.0)


class TestLoadFrames:
    def test_video_and_errors(self, tmp_path):
        write_video(tmp_path / "v.mp4", constant_frames(3, 16, 16), fps=5)
        frames, names, fps = load_frames(tmp_path / "v.mp4")
        assert len(frames) == 3 and names[0] == f"{tmp_path / 'v.mp4'}#0" and fps == pytest.approx(5)
        (tmp_path / "bad.mp4").write_bytes(b"not a video")
        with pytest.raises(ValueError, match="bad.mp4"):
            load_frames(tmp_path / "bad.mp4")


def _small_models():
    from vid2depth.config import ModelConfig
    from vid2depth.models import build_models

    torch.manual_seed(0)
    return tuple(m.eval() for m in build_models(ModelConfig(3, 0.125)))


def _random_frames(n=4):
    return [np.random.default_rng(k).integers(0, 256, (32, 64, 3), dtype=np.uint8) for k in range(n)]


def test_helpers_run_where_the_model_is(monkeypatch):
    # A machine with CUDA (faked) and models on the CPU (`demo --device cpu`): without a device
    # argument nothing may move to CUDA, which this CPU build would refuse.
    from vid2depth.eval.evaluate import evaluate_pose_snippets

    depth_net, pose_net = _small_models()
    frames = _random_frames()
    expected_depth = predict_depth(depth_net, frames, 32, 64, "cpu")
    expected_trajectory = predict_trajectory(pose_net, frames, 3, 32, 64, "cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    np.testing.assert_array_equal(predict_depth(depth_net, frames, 32, 64), expected_depth)
    np.testing.assert_array_equal(predict_trajectory(pose_net, frames, 3, 32, 64), expected_trajectory)
    ate = evaluate_pose_snippets(pose_net, frames, expected_trajectory, 3, 32, 64, progress=False)
    assert ate["num_snippets"] == 2 and np.isfinite(ate["ate_rmse"]["mean"])
    # A model without parameters runs on the CPU.
    assert predict_depth(ConstantDisp(), frames, 32, 64).shape == (4, 32, 64)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(no_tf32):
    depth_net, pose_net = _small_models()
    frames = _random_frames()
    cpu = predict_depth(depth_net, frames, 32, 64, "cpu")
    cpu_traj = predict_trajectory(pose_net, frames, 3, 32, 64, "cpu")
    # Without a device argument the helpers follow the models onto the GPU.
    gpu = predict_depth(depth_net.cuda(), frames, 32, 64)
    gpu_traj = predict_trajectory(pose_net.cuda(), frames, 3, 32, 64)
    # TF32 off (no_tf32): float32 on both sides, differing in summation order only.
    np.testing.assert_allclose(gpu, cpu, rtol=1e-4)
    np.testing.assert_allclose(gpu_traj, cpu_traj, atol=1e-5)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_machine_with_models_on_the_cpu():
    depth_net, _ = _small_models()
    assert predict_depth(depth_net, _random_frames(), 32, 64).shape == (4, 32, 64)
