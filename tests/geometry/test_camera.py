import math

import pytest
import torch

from vid2depth.geometry.camera import (
    backproject,
    crop_intrinsics,
    fields_of_view,
    intrinsics_from_hfov,
    intrinsics_pyramid,
    invert_intrinsics,
    make_intrinsics,
    pixel_grid,
    project,
    scale_intrinsics,
    transform_points,
    transfer_intrinsics,
    validate_intrinsics,
)


def _K(batch=1, dtype=torch.float32):
    return make_intrinsics(100.0, 110.0, 20.0, 10.0, dtype=dtype).expand(batch, 3, 3).clone()


class TestValidate:
    def test_good(self):
        validate_intrinsics(_K(2), height=21, width=41)

    @pytest.mark.parametrize(
        "index, value, message",
        [((0, 0), 0.0, "fx"), ((1, 1), -1.0, "fy"), ((0, 2), float("nan"), "non-finite")],
    )
    def test_bad_values(self, index, value, message):
        K = _K(1)
        K[0][index] = value
        with pytest.raises(ValueError, match=message):
            validate_intrinsics(K)

    def test_principal_point_outside(self):
        with pytest.raises(ValueError, match="cx=20.0"):
            validate_intrinsics(_K(), height=21, width=20)
        with pytest.raises(ValueError, match="cy=10.0"):
            validate_intrinsics(_K(), height=10, width=41)

    def test_bad_shape(self):
        with pytest.raises(ValueError, match="K must have shape"):
            validate_intrinsics(torch.eye(4))


class TestIntrinsicsTransforms:
    def test_hfov(self):
        K = intrinsics_from_hfov(416, 128, 90.0)
        assert K[0, 0].item() == pytest.approx(208.0)
        assert K[1, 1].item() == pytest.approx(208.0)
        assert K[0, 2].item() == pytest.approx(207.5)
        assert K[1, 2].item() == pytest.approx(63.5)
        with pytest.raises(ValueError, match="field of view"):
            intrinsics_from_hfov(416, 128, 0.0)

    def test_scale_hand_computed(self):
        # Halving a 4-pixel row: old centres 0..3, new centres 0..1 sit at old 0.5 and 2.5.
        K = make_intrinsics(10.0, 10.0, 0.5, 0.5)
        half = scale_intrinsics(K, 0.5, 0.5)
        assert half[0, 0].item() == 5.0
        assert half[0, 2].item() == pytest.approx(0.0)

    def test_scale_maps_points_consistently(self):
        # A 3D point projects to u; after resizing it must project to (u + 0.5) s - 0.5.
        K = _K(1, torch.float64)
        point = torch.tensor([[[[0.3, -0.2, 2.0]]]], dtype=torch.float64)
        u = project(point, K)[0][0, 0, 0]
        u2 = project(point, scale_intrinsics(K, 0.25, 0.5))[0][0, 0, 0]
        assert u2[0].item() == pytest.approx((u[0].item() + 0.5) * 0.25 - 0.5)
        assert u2[1].item() == pytest.approx((u[1].item() + 0.5) * 0.5 - 0.5)

    def test_crop(self):
        K = crop_intrinsics(_K(), 5, 3)
        assert K[0, 0, 2].item() == 15.0 and K[0, 1, 2].item() == 7.0
        assert K[0, 0, 0].item() == 100.0

    def test_pyramid(self):
        Ks = intrinsics_pyramid(_K(3), 4)
        assert Ks.shape == (3, 4, 3, 3)
        torch.testing.assert_close(Ks[:, 0], _K(3))
        assert Ks[0, 3, 0, 0].item() == pytest.approx(100.0 / 8)
        assert Ks[0, 3, 0, 2].item() == pytest.approx((20.0 + 0.5) / 8 - 0.5)

    def test_inverse(self):
        K = _K(3, torch.float64)
        torch.testing.assert_close(invert_intrinsics(K) @ K, torch.eye(3, dtype=torch.float64).expand(3, 3, 3))


class TestFieldsOfView:
    def test_inverts_intrinsics_from_hfov(self):
        K = intrinsics_from_hfov(208, 64, 50.9)
        hfov, vfov = fields_of_view(K, 64, 208)
        assert float(hfov) == pytest.approx(50.9, abs=1e-4)
        # Square pixels: the vertical field of view of the same focal over 64 rows.
        assert float(vfov) == pytest.approx(math.degrees(2 * math.atan(32 / float(K[0, 0]))), abs=1e-4)

    def test_hand_computed_and_batched(self):
        # fx = W / 2 gives 90 degrees; fy = H / (2 tan 30) gives 60.
        K = torch.stack([make_intrinsics(50.0, 20 / (2 * math.tan(math.radians(30))), 49.5, 9.5)] * 3)
        hfov, vfov = fields_of_view(K, 20, 100)
        assert hfov.shape == (3,)
        torch.testing.assert_close(hfov, torch.full((3,), 90.0))
        torch.testing.assert_close(vfov, torch.full((3,), 60.0))


class TestTransferIntrinsics:
    def test_identity_when_nothing_changed(self):
        K, K_ref = _K()[0], make_intrinsics(80.0, 80.0, 30.0, 12.0)
        torch.testing.assert_close(transfer_intrinsics(K, K_ref, K_ref), K)

    def test_resize_and_crop_carry_over_exactly(self):
        # Whatever K_from -> K_to did (a zoom, then a crop), the same happens to K.
        K_from, K = make_intrinsics(80.0, 80.0, 30.0, 12.0, torch.float64), _K(dtype=torch.float64)[0]
        K_to = crop_intrinsics(scale_intrinsics(K_from, 1.1, 1.05), 3.0, 2.0)
        expected = crop_intrinsics(scale_intrinsics(K, 1.1, 1.05), 3.0, 2.0)
        torch.testing.assert_close(transfer_intrinsics(K, K_from, K_to), expected)

    def test_one_camera_to_a_batch_of_augmentations(self):
        K_from = make_intrinsics(80.0, 80.0, 30.0, 12.0, torch.float64)
        zooms = (1.0, 1.07, 1.15)
        K_to = torch.stack([scale_intrinsics(K_from, z, z) for z in zooms])  # (3, 3, 3)
        K = _K(dtype=torch.float64)[0]
        out = transfer_intrinsics(K, K_from, K_to)
        assert out.shape == (3, 3, 3)
        for b, z in enumerate(zooms):
            torch.testing.assert_close(out[b], scale_intrinsics(K, z, z))

    def test_gradcheck(self):
        K_from = make_intrinsics(80.0, 80.0, 30.0, 12.0, torch.float64)
        K_to = crop_intrinsics(scale_intrinsics(K_from, 1.1, 1.1), 2.0, 1.0)
        K = _K(dtype=torch.float64)[0].requires_grad_()
        assert torch.autograd.gradcheck(lambda k: transfer_intrinsics(k, K_from, K_to), (K,))


class TestBackprojectProject:
    def test_grid(self):
        grid = pixel_grid(2, 3)
        assert grid.shape == (2, 3, 2)
        assert grid[1, 2].tolist() == [2.0, 1.0]

    def test_hand_computed(self):
        K = make_intrinsics(1.0, 1.0, 0.0, 0.0).unsqueeze(0)
        depth = torch.full((1, 1, 2, 2), 2.0)
        points = backproject(depth, invert_intrinsics(K))
        assert points[0, 1, 1].tolist() == [2.0, 2.0, 2.0]
        assert points[0, 0, 1].tolist() == [2.0, 0.0, 2.0]

    @pytest.mark.parametrize("batch", [1, 3])
    def test_round_trip(self, batch):
        K = _K(batch, torch.float64)
        depth = torch.rand(batch, 1, 5, 7, dtype=torch.float64) * 10 + 0.5
        pixels, in_front = project(backproject(depth, invert_intrinsics(K)), K)
        assert pixels.shape == (batch, 5, 7, 2) and in_front.all()
        torch.testing.assert_close(pixels, pixel_grid(5, 7, dtype=torch.float64).expand(batch, 5, 7, 2))

    def test_behind_camera_flagged_and_finite(self):
        points = torch.tensor([[[[1.0, 1.0, -2.0], [1.0, 1.0, 0.0], [1.0, 1.0, 1.0]]]])
        pixels, in_front = project(points, _K())
        assert in_front.tolist() == [[[False, False, True]]]
        assert torch.isfinite(pixels).all()

    def test_mismatched_shapes(self):
        with pytest.raises(ValueError, match="K_inv"):
            backproject(torch.ones(2, 1, 3, 3), torch.eye(3).expand(3, 3, 3))
        with pytest.raises(ValueError, match="depth"):
            backproject(torch.ones(2, 3, 3), torch.eye(3).expand(2, 3, 3))

    def test_transform_points(self):
        T = torch.eye(4).unsqueeze(0)
        T[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
        out = transform_points(T, torch.zeros(1, 2, 2, 3))
        assert out[0, 1, 1].tolist() == [1.0, 2.0, 3.0]

    def test_gradcheck(self):
        K_inv = invert_intrinsics(_K(2, torch.float64))
        depth = (torch.rand(2, 1, 3, 4, dtype=torch.float64) + 1).requires_grad_()
        assert torch.autograd.gradcheck(lambda d: backproject(d, K_inv), (depth,))
        points = (torch.rand(2, 3, 4, 3, dtype=torch.float64) + 1).requires_grad_()
        assert torch.autograd.gradcheck(lambda p: project(p, _K(2, torch.float64))[0], (points,))
