from __future__ import annotations

import numpy as np
import pytest
import torch

from vid2depth.config import DataConfig
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.geometry.warp import inverse_warp
from vid2depth.data.augment import (
    AugmentParams,
    augment_example,
    example_rng,
    photometric_augment,
    rotate_cameras,
    sample_augment_params,
    zoom_and_crop,
)

K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 42.0, 7.5], [0.0, 0.0, 1.0]])


def ramp_images(num_frames: int, height: int, width: int) -> torch.Tensor:
    """Channel c of frame n is an affine function of (u, v): bilinear resampling reproduces it exactly."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    channels = [0.1 + 0.01 * u + 0.02 * v, 0.9 - 0.005 * u, 0.2 + 0.03 * v]
    frame = torch.stack(channels)  # (3, H, W)
    return torch.stack([frame + 0.01 * n for n in range(num_frames)])


class TestPhotometric:
    def test_hand_computed(self) -> None:
        images = torch.full((2, 3, 4, 5), 0.5)
        out = photometric_augment(images, gamma=2.0, brightness=2.0, color=(1.0, 0.5, 2.0))
        # 0.5^2 = 0.25, * 2 = 0.5, then per channel * (1, 0.5, 2) = (0.5, 0.25, 1.0)
        expected = torch.tensor([0.5, 0.25, 1.0]).view(1, 3, 1, 1).expand(2, 3, 4, 5)
        torch.testing.assert_close(out, expected)

    def test_clipped_and_same_for_every_frame(self) -> None:
        images = torch.rand(3, 3, 6, 7)
        images[1] = images[0]
        out = photometric_augment(images, gamma=0.8, brightness=2.0, color=(1.2, 1.1, 0.8))
        assert out.min() >= 0 and out.max() <= 1
        assert (out == 1).any()
        torch.testing.assert_close(out[0], out[1])

    def test_identity(self) -> None:
        images = torch.rand(2, 3, 4, 5)
        torch.testing.assert_close(photometric_augment(images, 1.0, 1.0, (1.0, 1.0, 1.0)), images)

    def test_bad_shape(self) -> None:
        with pytest.raises(ValueError, match="images"):
            photometric_augment(torch.rand(3, 4, 5), 1.0, 1.0, (1.0, 1.0, 1.0))


class TestZoomAndCrop:
    def test_identity(self) -> None:
        images = torch.rand(3, 3, 16, 48)
        depth = torch.rand(3, 1, 16, 48)
        out, out_K, out_depth = zoom_and_crop(images, K, 16, 48, 0, 0, depth)
        torch.testing.assert_close(out, images)
        torch.testing.assert_close(out_K, K)
        torch.testing.assert_close(out_depth, depth)

    def test_image_and_intrinsics_agree(self) -> None:
        """A 3D point projects, with the new intrinsics, onto the augmented pixel showing the
        content the original image shows at its projection with the old intrinsics."""
        height, width = 16, 48
        images = ramp_images(2, height, width)
        zoom_h, zoom_w, top, left = 18, 55, 1, 4
        out, out_K, _ = zoom_and_crop(images, K.double(), zoom_h, zoom_w, top, left)
        assert out.shape == images.shape
        sx, sy = zoom_w / width, zoom_h / height
        # Augmented pixel (u', v') comes from original coordinate ((u' + left + 0.5) / s - 0.5).
        v2, u2 = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
        u = (u2 + left + 0.5) / sx - 0.5
        v = (v2 + top + 0.5) / sy - 0.5
        expected = torch.stack([0.1 + 0.01 * u + 0.02 * v, 0.9 - 0.005 * u, 0.2 + 0.03 * v])
        inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
        torch.testing.assert_close(out[0][:, inside], expected[:, inside])
        # The same map through the intrinsics: project points with both matrices.
        points = torch.tensor([[0.3, -0.2, 2.0], [-1.0, 0.4, 5.0], [0.05, 0.1, 1.0]], dtype=torch.float64)
        old = (K.double() @ points.T).T
        new = (out_K @ points.T).T
        old_uv = old[:, :2] / old[:, 2:]
        new_uv = new[:, :2] / new[:, 2:]
        torch.testing.assert_close(new_uv[:, 0], (old_uv[:, 0] + 0.5) * sx - 0.5 - left)
        torch.testing.assert_close(new_uv[:, 1], (old_uv[:, 1] + 0.5) * sy - 0.5 - top)

    def test_depth_is_never_blended(self) -> None:
        depth = torch.zeros(2, 1, 16, 48)
        depth[:, :, ::2, ::3] = torch.rand(2, 1, 8, 16) + 1.0
        _, _, out_depth = zoom_and_crop(torch.rand(2, 3, 16, 48), K, 18, 52, 2, 3, depth)
        assert out_depth.shape == depth.shape
        assert set(out_depth.unique().tolist()) <= set(depth.unique().tolist())

    @pytest.mark.parametrize(
        "zoom, offset, match",
        [((15, 48), (0, 0), "smaller than the crop"), ((18, 50), (3, 0), "does not fit"), ((18, 50), (0, -1), "does not fit")],
    )
    def test_bad_geometry(self, zoom, offset, match) -> None:
        with pytest.raises(ValueError, match=match):
            zoom_and_crop(torch.rand(2, 3, 16, 48), K, *zoom, *offset)

    def test_bad_shapes(self) -> None:
        with pytest.raises(ValueError, match="K"):
            zoom_and_crop(torch.rand(2, 3, 16, 48), K[None], 16, 48, 0, 0)
        with pytest.raises(ValueError, match="depth"):
            zoom_and_crop(torch.rand(2, 3, 16, 48), K, 16, 48, 0, 0, torch.rand(2, 1, 16, 40))


class TestRotateCameras:
    def test_no_rotation_returns_the_frames(self) -> None:
        images = torch.rand(3, 3, 16, 48, dtype=torch.float64)
        torch.testing.assert_close(rotate_cameras(images, K, torch.zeros(3, 3)), images)

    def test_equals_the_warp_of_a_pure_rotation_at_any_depth(self) -> None:
        """Turning the camera is the warp by T = [R | 0], which depends on no depth: the losses'
        own warp, with two unrelated depth maps, gives the same frames."""
        images = torch.rand(2, 3, 16, 48, dtype=torch.float64)
        angles = torch.tensor([[0.01, -0.02, 0.005], [-0.015, 0.01, -0.01]], dtype=torch.float64)
        rotated = rotate_cameras(images, K, angles)
        T = pose_vec_to_mat(torch.cat([torch.zeros(2, 3, dtype=torch.float64), angles], dim=1))
        for depth in (torch.full((2, 1, 16, 48), 3.0, dtype=torch.float64), 1 + 20 * torch.rand(2, 1, 16, 48, dtype=torch.float64)):
            warped, _ = inverse_warp(images, depth, T, K.double().expand(2, 3, 3))
            torch.testing.assert_close(rotated, warped)

    def test_a_turn_and_its_inverse_restore_the_interior(self) -> None:
        images = ramp_images(1, 16, 48)  # affine in (u, v): bilinear resampling is exact on it
        angle = torch.tensor([[0.0, 0.03, 0.0]], dtype=torch.float64)
        there = rotate_cameras(images, K, angle)
        back = rotate_cameras(there, K, -angle)
        # A yaw of 0.03 rad moves pixels by about fx * 0.03 = 1.2 px: away from the edges both
        # passes sample inside the image, and the affine ramp is reproduced to rounding.
        torch.testing.assert_close(back[..., 3:-3, 4:-4], images[..., 3:-3, 4:-4], atol=2e-3, rtol=0)
        assert (there - images).abs().max() > 0.005

class TestSampling:
    config = DataConfig()

    def test_within_ranges(self) -> None:
        for index in range(200):
            p = sample_augment_params(example_rng(0, 0, index), self.config, 128, 416)
            assert 0.8 <= p.gamma <= 1.2
            assert 0.5 <= p.brightness <= 2.0
            assert all(0.8 <= c <= 1.2 for c in p.color)
            assert 128 <= p.zoom_height <= int(128 * 1.15) and 416 <= p.zoom_width <= int(416 * 1.15)
            assert 0 <= p.top <= p.zoom_height - 128 and 0 <= p.left <= p.zoom_width - 416

    def test_pure_function_of_seed_epoch_index(self) -> None:
        draw = lambda s, e, i: sample_augment_params(example_rng(s, e, i), self.config, 128, 416)  # noqa: E731
        assert draw(1, 2, 3) == draw(1, 2, 3)
        assert len({draw(1, 2, 3), draw(1, 2, 4), draw(1, 3, 3), draw(2, 2, 3)}) == 4

    def test_fixed_ranges_give_fixed_params(self) -> None:
        config = DataConfig(gamma_range=(1.1, 1.1), brightness_range=(0.7, 0.7), color_range=(1.0, 1.0), scale_range=(1.0, 1.0))
        p = sample_augment_params(np.random.default_rng(0), config, 32, 96)
        assert p == AugmentParams(1.1, 0.7, (1.0, 1.0, 1.0), 32, 96, 0, 0)


def test_augment_example_composes_both() -> None:
    images = ramp_images(3, 16, 48).float().clamp(0, 1)
    params = AugmentParams(1.0, 0.5, (1.0, 1.0, 1.0), 16, 48, 0, 0)
    out, out_K, depth = augment_example(images, K, params)
    torch.testing.assert_close(out, images * 0.5)
    torch.testing.assert_close(out_K, K)
    assert depth is None
    params = AugmentParams(1.0, 1.0, (1.0, 1.0, 1.0), 20, 60, 2, 5)
    out, out_K, _ = augment_example(images, K, params)
    expected_images, expected_K, _ = zoom_and_crop(images, K, 20, 60, 2, 5)
    torch.testing.assert_close(out, expected_images)
    torch.testing.assert_close(out_K, expected_K)
