import json

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from vid2depth.data.format import read_kitti_poses
from vid2depth.data.prepare import View, make_views
from vid2depth.eval.infer import (
    INFER_SHAPES,
    SIZE_MULTIPLE,
    crop_views,
    focal_scale,
    frame_intrinsics,
    images_to_tensor,
    infer_to_files,
    load_frames,
    merge_crop_depths,
    native_size,
    output_size,
    point_cloud,
    predict_depth,
    predict_snippet_motions,
    predict_trajectory,
    snippet_poses,
)
from vid2depth.eval.visualize import read_ply, write_video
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

    def test_field_of_view_is_the_inputs(self):
        # 90 degrees over 1280 columns: fx = fy = 640 at the input, then the resize's own factors;
        # squashed to 64x208, fy = 640 * 64 / 720.
        K = frame_intrinsics(720, 1280, 64, 208, hfov_deg=90.0)
        np.testing.assert_allclose(K.numpy(), [[104, 0, 103.5], [0, 640 * 64 / 720, 31.5], [0, 0, 1]], rtol=1e-6)
        K = frame_intrinsics(720, 1280, 120, 208, hfov_deg=90.0)  # native: 208 / 1280 and 120 / 720
        np.testing.assert_allclose(K.numpy(), [[104, 0, 103.5], [0, 640 / 6, 59.5], [0, 0, 1]], rtol=1e-6)

    def test_training_intrinsics_at_the_output_size(self):
        K_train = [[40.0, 0.0, 30.0], [0.0, 36.0, 14.0], [0.0, 0.0, 1.0]]
        # At the training size they are themselves (the default train_size is the output size).
        np.testing.assert_allclose(frame_intrinsics(48, 80, 32, 64, train_intrinsics=K_train).numpy(), K_train)
        np.testing.assert_allclose(frame_intrinsics(48, 80, 32, 64, train_intrinsics=K_train, train_size=(32, 64)),
                                   K_train)
        # Native 40x64: the training frame is the middle 32 rows, 4 below the top.
        K = frame_intrinsics(48, 80, 40, 64, train_intrinsics=K_train, train_size=(32, 64))
        np.testing.assert_allclose(K.numpy(), [[40, 0, 30], [0, 36, 18], [0, 0, 1]])
        # Twice the width: twice the focal lengths, centres by the pixel-centre rule; 64 rows, no margin.
        K = frame_intrinsics(96, 160, 64, 128, train_intrinsics=K_train, train_size=(32, 64))
        np.testing.assert_allclose(K.numpy(), [[80, 0, 60.5], [0, 72, 28.5], [0, 0, 1]])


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


class RowDepth(nn.Module):
    """Depth `r + 1` at row r of whatever it is given (disparity 1 / (r + 1)): each crop's depth is
    a known function of its own rows."""

    def forward(self, image):
        rows = torch.arange(image.shape[2], dtype=image.dtype)[None, None, :, None]
        return [1.0 / (rows + 1.0).expand(image.shape[0], 1, -1, image.shape[3])]


class GreyDepth(nn.Module):
    """Disparity = the pixel's red value in [0, 1]: depth is a function of the frame's content."""

    def forward(self, image):
        return [image[:, :1]]


class InputSizes(nn.Module):
    """An ego-motion stub that records the size of the stacks it sees; no motion."""

    def __init__(self):
        super().__init__()
        self.sizes = set()

    def forward(self, stack):
        self.sizes.add(tuple(stack.shape[2:]))
        return torch.zeros(stack.shape[0], stack.shape[1] // 3 - 1, 6)


class TestNativeSize:
    def test_hand_computed(self):
        # 1280 wide to 208: s = 0.1625, 720 rows -> 117 -> 120 (the nearest multiple of 8).
        assert native_size(720, 1280, 64, 208) == (120, 208)
        # KITTI: 375 * 416 / 1242 = 125.6 rows -> 128, the training size.
        assert native_size(375, 1242, 128, 416) == (128, 416)
        # A portrait frame: 1280 * 208 / 720 = 369.8 -> 368.
        assert native_size(1280, 720, 64, 208) == (368, 208)

    def test_focal_ratio(self):
        # Training fx 240 px, input fx 1000 px: s = 0.24; 172.8 -> 176 rows, 307.2 -> 304 columns.
        K_train = [[240.0, 0.0, 103.5], [0.0, 240.0, 31.5], [0.0, 0.0, 1.0]]
        s = focal_scale(720, 1280, (1000.0, 1000.0, 639.5, 359.5), train_intrinsics=K_train)
        assert s == pytest.approx(0.24)
        assert native_size(720, 1280, 64, 208, scale=s) == (176, 304)
        # A 90 degree field of view over 1280 columns is fx = 640: s = 0.375, 270 -> 272, 480.
        s = focal_scale(720, 1280, hfov_deg=90.0, train_intrinsics=K_train)
        assert s == pytest.approx(0.375)
        assert native_size(720, 1280, 64, 208, scale=s) == (272, 480)
        # Either camera unknown: no focal scale (the width rule).
        assert focal_scale(720, 1280, (1000.0, 1000.0, 639.5, 359.5)) is None
        assert focal_scale(720, 1280, train_intrinsics=K_train) is None

    def test_training_aspect_gives_the_training_size(self):
        assert native_size(96, 312, 64, 208) == (64, 208)
        assert native_size(32, 64, 32, 64) == (32, 64)
        # Also a training size that is no multiple of 8 (loss.num_scales < 4 allows one).
        assert native_size(20, 24, 10, 12) == (10, 12)
        assert native_size(10, 12, 10, 12) == (10, 12)

    def test_rounding_half_up_and_minimum(self):
        assert native_size(20, 64, 32, 64) == (24, 64)  # 20 / 8 = 2.5 -> 3 multiples (not banker's 2)
        assert native_size(12, 64, 32, 64) == (16, 64)
        assert native_size(10, 1000, 32, 64) == (8, 64)  # 0.64 rows: at least one multiple

    def test_bad_inputs(self):
        for scale in (0.0, -1.0, float("nan"), float("inf")):
            with pytest.raises(ValueError, match="scale"):
                native_size(720, 1280, 64, 208, scale=scale)
        with pytest.raises(ValueError, match="sizes must be >= 1"):
            native_size(0, 1280, 64, 208)

    def test_output_size_per_shape(self):
        assert output_size("native", 720, 1280, 64, 208) == (120, 208)
        assert output_size("native", 720, 1280, 64, 208, scale=0.24) == (176, 304)
        assert output_size("crops", 720, 1280, 64, 208, scale=0.24) == (120, 208)  # by the width
        assert output_size("squash", 720, 1280, 64, 208, scale=0.24) == (64, 208)
        assert INFER_SHAPES == ("native", "crops", "squash") and SIZE_MULTIPLE == 8
        with pytest.raises(ValueError, match="shape must be one of"):
            output_size("stretch", 720, 1280, 64, 208)


class TestCrops:
    def test_views_are_prepares(self):
        assert crop_views(720, 1280, 64, 208) == make_views(720, 1280, 64, 208, crops="three")
        assert [(v.top, v.height) for v in crop_views(720, 1280, 64, 208)] == [(0, 394), (163, 394), (326, 394)]
        # KITTI is not taller than 128x416 (a crop would be 382 rows): the whole frame only.
        assert crop_views(375, 1242, 128, 416) == [View("", 0, 0, 375, 1242)]
        with pytest.raises(ValueError, match="over three crops"):
            crop_views(1920, 1080, 128, 416)  # crops of 332 rows at 0, 794, 1588

    def test_merge_hand_computed(self):
        # A 16x16 frame, training 8x16: crops of 8 rows at 0, 4, 8; native 16x16. Crop depth is
        # its own row + 1; each output row averages the log depths of the crops it lies in.
        frames = constant_frames(1, 16, 16)
        upper, middle, lower = np.arange(16) + 1.0, np.arange(16) - 3.0, np.arange(16) - 7.0
        expected = np.concatenate([upper[:4], np.sqrt(upper[4:8] * middle[4:8]),
                                   np.sqrt(middle[8:12] * lower[8:12]), lower[12:]])
        np.testing.assert_allclose(expected[:8], [1, 2, 3, 4, 5**0.5, 12**0.5, 21**0.5, 32**0.5])
        depth = predict_depth(RowDepth(), frames, 8, 16, "cpu", shape="crops")
        assert depth.shape == (1, 16, 16)
        np.testing.assert_allclose(depth[0], np.repeat(expected[:, None], 16, axis=1), rtol=1e-6)
        # The same through a 2x resize: a 32x32 frame, crops of 16 rows at 0, 8, 16 to 8 rows each.
        depth = predict_depth(RowDepth(), constant_frames(1, 32, 32), 8, 16, "cpu", shape="crops")
        assert depth.shape == (1, 16, 16)
        np.testing.assert_allclose(depth[0], np.repeat(expected[:, None], 16, axis=1), rtol=1e-6)

    def test_crops_that_agree_merge_exactly(self):
        # Depth a function of each input row's content: the crops agree where they overlap, and
        # the merged map is that function, with no step where one crop ends.
        frame = np.repeat(((np.arange(16) + 1) * 10).astype(np.uint8)[:, None, None], 16, axis=1).repeat(3, axis=2)
        depth = predict_depth(GreyDepth(), [frame], 8, 16, "cpu", shape="crops")
        rows = 255.0 / ((np.arange(16) + 1) * 10.0)
        np.testing.assert_allclose(depth[0], np.repeat(rows[:, None], 16, axis=1), rtol=1e-6)

    def test_real_sizes(self):
        # 1280x720 at 64x208: crop rows at the output scale are not whole; constant depth merges to itself.
        depth = predict_depth(ConstantDisp(), [np.zeros((720, 1280, 3), np.uint8)], 64, 208, "cpu", shape="crops")
        assert depth.shape == (1, 120, 208)
        np.testing.assert_allclose(depth, 4.0, rtol=1e-6)

    def test_one_view_is_native(self):
        frames = _random_frames(2)  # 32x64, not taller than a 32x48 model's aspect: one view
        assert len(crop_views(32, 64, 32, 48)) == 1
        depth_net, _ = _small_models()
        crops = predict_depth(depth_net, frames, 32, 48, "cpu", shape="crops")
        np.testing.assert_array_equal(crops, predict_depth(depth_net, frames, 32, 48, "cpu", shape="native"))
        assert crops.shape == (2, 24, 48)

    def test_bad_inputs(self):
        views = crop_views(16, 16, 8, 16)
        with pytest.raises(ValueError, match="3 views"):
            merge_crop_depths(np.ones((2, 8, 16)), views, 16, 16, 16, 16)
        with pytest.raises(ValueError, match="one size"):
            predict_depth(ConstantDisp(), constant_frames(1, 48, 80) + constant_frames(1, 47, 80), 32, 64,
                          shape="crops")


class TestShapes:
    def test_depth_sizes(self):
        frames = constant_frames(3, 48, 80)
        for shape, size in (("native", (40, 64)), ("crops", (40, 64)), ("squash", (32, 64))):
            depth = predict_depth(ConstantDisp(), frames, 32, 64, "cpu", batch_size=2, shape=shape)
            assert depth.shape == (3, *size), shape
            np.testing.assert_allclose(depth, 4.0, rtol=1e-6)
        assert predict_depth(ConstantDisp(), frames, 32, 64, "cpu", scale=0.5).shape == (3, 24, 40)

    def test_frames_of_sizes_that_come_out_alike(self):
        # KITTI's drives differ by a few pixels and come out at one native size.
        frames = constant_frames(1, 48, 80) + constant_frames(1, 47, 80)
        assert predict_depth(ConstantDisp(), frames, 32, 64, "cpu").shape == (2, 40, 64)
        with pytest.raises(ValueError, match="different sizes"):
            predict_depth(ConstantDisp(), constant_frames(1, 48, 80) + constant_frames(1, 64, 80), 32, 64)
        assert predict_depth(ConstantDisp(), constant_frames(1, 64, 80) + constant_frames(1, 10, 80), 32, 64,
                             shape="squash").shape == (2, 32, 64)

    def test_pose_input_sizes(self):
        frames = constant_frames(5, 48, 80)
        for shape, scale, size in (("native", None, (40, 64)), ("native", 0.5, (24, 40)),
                                   ("crops", 0.5, (40, 64)), ("squash", 0.5, (32, 64))):
            pose = InputSizes()
            predict_trajectory(pose, frames, 3, 32, 64, "cpu", shape=shape, scale=scale)
            assert pose.sizes == {size}, shape
        # The frame index read off constant frames is the same at any size.
        poses = predict_trajectory(FrameIndexPose(), frames, 3, 32, 64, "cpu", shape="native")
        np.testing.assert_allclose(poses[:, 0, 3], np.arange(5))


def _image_folder(folder, frames):
    folder.mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(folder / f"{i:04d}.png")
    return folder


def _textured_frames(n, height, width):
    """A textured strip sliding sideways."""
    texture = np.random.default_rng(0).integers(0, 256, (height, width + 4 * n, 3), dtype=np.uint8)
    return [np.ascontiguousarray(texture[:, 4 * i : 4 * i + width]) for i in range(n)]


def _cloud_matches(path, depth, K):
    """The PLY's points are the depth's pixels back-projected with K `[[fx, 0, cx], [0, fy, cy], ...]`."""
    points, _ = read_ply(path)
    height, width = depth.shape
    u, v, z = np.tile(np.arange(width), height), np.repeat(np.arange(height), width), depth.reshape(-1)
    np.testing.assert_allclose(points[:, 2], z, rtol=1e-5)
    np.testing.assert_allclose(points[:, 0], (u - K[0][2]) * z / K[0][0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(points[:, 1], (v - K[1][2]) * z / K[1][1], rtol=1e-4, atol=1e-5)


class TestInferToFiles:
    K_TRAIN = [[40.0, 0.0, 30.0], [0.0, 36.0, 14.0], [0.0, 0.0, 1.0]]  # at the model's 32x64

    @pytest.mark.parametrize("shape, size, cy", [("native", (40, 64), 18.0), ("crops", (40, 64), 18.0),
                                                 ("squash", (32, 64), 14.0)])
    def test_each_shape(self, tmp_path, shape, size, cy):
        depth_net, pose_net = _small_models()
        folder = _image_folder(tmp_path / "seq", _textured_frames(4, 48, 80))
        out = tmp_path / "out"
        summary = infer_to_files(depth_net, pose_net, 3, 32, 64, folder, out, ply_frames=[1], progress=False,
                                 train_intrinsics=self.K_TRAIN, shape=shape)
        assert summary["shape"] == shape and summary["output_size"] == list(size)
        assert summary["model_size"] == [32, 64] and summary["input_size"] == [48, 80]
        assert summary.get("crops") == (3 if shape == "crops" else None)
        assert json.loads((out / "summary.json").read_text()) == summary
        depth = np.load(out / "depth" / "frame_000001.npy")
        assert depth.shape == size and np.all(depth > 0)
        assert np.asarray(Image.open(out / "depth" / "frame_000001.png")).shape == (*size, 3)
        assert read_kitti_poses(out / "trajectory_kitti.txt").shape == (4, 4, 4)
        # The training camera at the output size: the focal lengths of the model size's width
        # (64 both), the training frame as the middle rows.
        _cloud_matches(out / "cloud_frame_000001.ply", depth, [[40, 0, 30], [0, 36, cy]])

    def test_focal_lengths_set_the_native_scale(self, tmp_path):
        depth_net, pose_net = _small_models()
        folder = _image_folder(tmp_path / "seq", _textured_frames(1, 48, 80))
        # The input's fx is 100 px, the training's 40: s = 0.4, 19.2 x 32 -> 16x32.
        summary = infer_to_files(depth_net, pose_net, 3, 32, 64, folder, tmp_path / "out", ply_frames=[0],
                                 progress=False, intrinsics=(100.0, 100.0, 39.5, 23.5), train_intrinsics=self.K_TRAIN,
                                 shape="native")
        assert summary["output_size"] == [16, 32] and summary["scale_from"] == "focal length"
        depth = np.load(tmp_path / "out" / "depth" / "frame_000000.npy")
        assert depth.shape == (16, 32)
        # The input's camera scaled by (32 / 80, 16 / 48).
        _cloud_matches(tmp_path / "out" / "cloud_frame_000000.ply", depth, [[40, 0, 15.5], [0, 100 / 3, 7.5]])
        # Without the training camera: by the width.
        summary = infer_to_files(depth_net, pose_net, 3, 32, 64, folder, tmp_path / "o2", progress=False,
                                 intrinsics=(100.0, 100.0, 39.5, 23.5), shape="native")
        assert summary["output_size"] == [40, 64] and summary["scale_from"] == "width"

    def test_training_aspect_is_as_before(self, tmp_path):
        # Frames of the training aspect: native is the training size, and every output is
        # byte for byte what squash (the behaviour before shapes) writes.
        depth_net, pose_net = _small_models()
        folder = _image_folder(tmp_path / "seq", _textured_frames(4, 64, 128))
        outputs = {}
        for shape in ("native", "squash"):
            out = tmp_path / shape
            summary = infer_to_files(depth_net, pose_net, 3, 32, 64, folder, out, ply_frames=[0, 3], progress=False,
                                     hfov_deg=60.0, shape=shape)
            assert summary["output_size"] == [32, 64]
            outputs[shape] = {p.relative_to(out): p.read_bytes() for p in sorted(out.rglob("*"))
                              if p.is_file() and p.name != "summary.json"}
        assert outputs["native"].keys() == outputs["squash"].keys()
        for name, data in outputs["native"].items():
            assert data == outputs["squash"][name], name

    def test_bad_shape_fails_before_writing(self, tmp_path):
        folder = _image_folder(tmp_path / "seq", _textured_frames(1, 48, 80))
        with pytest.raises(ValueError, match="shape must be one of"):
            infer_to_files(ConstantDisp(), FrameIndexPose(), 3, 32, 64, folder, tmp_path / "out", shape="stretch")
        with pytest.raises(ValueError, match="over three crops"):
            infer_to_files(ConstantDisp(), FrameIndexPose(), 3, 8, 64, folder, tmp_path / "out", shape="crops")
        assert not (tmp_path / "out").exists()


def test_pose_every_and_the_fused_cloud(tmp_path):
    from vid2depth.eval.fuse import fuse_point_cloud
    from vid2depth.eval.infer import predict_trajectory

    depth_net, pose_net = _small_models()
    frames = _textured_frames(8, 32, 64)
    folder = _image_folder(tmp_path / "seq", frames)
    K = TestInferToFiles.K_TRAIN
    summary = infer_to_files(depth_net, pose_net, 3, 32, 64, folder, tmp_path / "out", progress=False,
                             train_intrinsics=K, pose_every=3, fused_cloud_every=1, fps=5.0)
    # Frames 0, 3, 6: the trajectory the pose network gives for those frames alone.
    assert summary["trajectory_frames"] == [0, 3, 6] and summary["pose_every"] == 3
    poses = read_kitti_poses(tmp_path / "out" / "trajectory_kitti.txt")
    expected = predict_trajectory(pose_net, [frames[i] for i in (0, 3, 6)], 3, 32, 64)
    np.testing.assert_allclose(poses, expected, atol=1e-5)
    np.testing.assert_allclose(np.loadtxt(tmp_path / "out" / "trajectory_tum.txt")[:, 0], [0.0, 0.6, 1.2])
    # cloud.ply: the depth of those frames moved by those poses (fuse_point_cloud's own result).
    depths = np.stack([np.load(tmp_path / "out" / "depth" / f"frame_{i:06d}.npy") for i in (0, 3, 6)])
    want, want_colours = fuse_point_cloud(depths, np.stack([frames[i] for i in (0, 3, 6)]), np.array(K), poses)
    points, colours = read_ply(tmp_path / "out" / "cloud.ply")
    np.testing.assert_allclose(points, want, atol=1e-4)
    np.testing.assert_array_equal(colours, want_colours)
    assert summary["outputs"]["fused_cloud"] == str(tmp_path / "out" / "cloud.ply")
    # Too few frames at the stride for a trajectory: refused before any work.
    with pytest.raises(ValueError, match="2 frame\\(s\\) at --pose-every 4"):
        infer_to_files(depth_net, pose_net, 3, 32, 64, folder, tmp_path / "o2", progress=False, pose_every=4,
                       fused_cloud_every=1)
    with pytest.raises(ValueError, match="--pose-every must be >= 1"):
        infer_to_files(depth_net, pose_net, 3, 32, 64, folder, tmp_path / "o3", progress=False, pose_every=0)
