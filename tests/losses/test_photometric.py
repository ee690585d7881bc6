import pytest
import torch
import torch.nn.functional as F
from skimage.metrics import structural_similarity

from vid2depth.losses.photometric import SSIM_C1, SSIM_C2, box_mean3x3, pool_mask, reconstruction_map, ssim_map

pytestmark = pytest.mark.usefixtures("one_thread")


def _smooth_noise(*shape, seed=0, dtype=torch.float32):
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(*shape, generator=generator, dtype=torch.float64)
    return F.avg_pool2d(F.pad(noise, (1, 1, 1, 1), mode="replicate"), 3, 1).to(dtype)


class TestReconstructionMap:
    def test_hand_computed(self):
        warped = torch.zeros(1, 2, 1, 3)
        target = torch.tensor([[[[0.2, -0.4, 1.0]], [[0.6, 0.4, 0.0]]]])
        expected = torch.tensor([[[[0.4, 0.4, 0.5]]]])
        torch.testing.assert_close(reconstruction_map(warped, target), expected)
        mask = torch.tensor([[[[1.0, 0.0, 1.0]]]])
        torch.testing.assert_close(reconstruction_map(warped, target, mask), expected * mask)

    @pytest.mark.parametrize("batch", [1, 3])
    def test_shape_and_no_mask_equals_all_ones(self, batch):
        a, b = torch.rand(batch, 3, 5, 7), torch.rand(batch, 3, 5, 7)
        out = reconstruction_map(a, b)
        assert out.shape == (batch, 1, 5, 7)
        torch.testing.assert_close(out, reconstruction_map(a, b, torch.ones(batch, 1, 5, 7)))
        assert torch.equal(reconstruction_map(a, a), torch.zeros(batch, 1, 5, 7))

    def test_gradcheck(self):
        a = torch.rand(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
        b = torch.rand(2, 3, 4, 5, dtype=torch.float64)
        mask = (torch.rand(2, 1, 4, 5) > 0.3).double()
        assert torch.autograd.gradcheck(lambda x: reconstruction_map(x, b, mask), (a,))

    def test_bad_shapes_raise(self):
        with pytest.raises(ValueError, match="target"):
            reconstruction_map(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 5))
        with pytest.raises(ValueError, match="mask"):
            reconstruction_map(torch.rand(1, 3, 4, 4), torch.rand(1, 3, 4, 4), torch.ones(1, 3, 4, 4))


class TestBoxMean3x3:
    @pytest.mark.parametrize("shape", [(1, 1, 3, 3), (2, 3, 5, 9), (3, 2, 17, 4)])
    def test_equals_avg_pool_values_and_gradients(self, shape):
        x = torch.rand(*shape, dtype=torch.float64, requires_grad=True)
        weights = torch.rand(shape[0], shape[1], shape[2] - 2, shape[3] - 2, dtype=torch.float64)
        ours, reference = box_mean3x3(x), F.avg_pool2d(x, 3, 1)
        torch.testing.assert_close(ours, reference, atol=1e-15, rtol=0)
        (grad,) = torch.autograd.grad((ours * weights).sum(), x)
        (expected,) = torch.autograd.grad((reference * weights).sum(), x)
        torch.testing.assert_close(grad, expected, atol=1e-15, rtol=0)

    def test_float32_within_rounding_of_avg_pool(self):
        x = torch.rand(2, 3, 40, 56)
        torch.testing.assert_close(box_mean3x3(x), F.avg_pool2d(x, 3, 1), atol=1e-6, rtol=0)

    def test_hand_computed(self):
        x = torch.arange(12.0).reshape(1, 1, 3, 4)  # rows 0..3, 4..7, 8..11
        torch.testing.assert_close(box_mean3x3(x), torch.tensor([[[[5.0, 6.0]]]]))
        assert torch.equal(x, torch.arange(12.0).reshape(1, 1, 3, 4))  # input untouched

    def test_gradcheck(self):
        x = torch.rand(2, 2, 4, 5, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(box_mean3x3, (x,))
        assert torch.autograd.gradgradcheck(box_mean3x3, (x,))

    def test_bad_inputs_raise(self):
        with pytest.raises(ValueError, match="3x3"):
            box_mean3x3(torch.rand(1, 1, 2, 5))
        with pytest.raises(ValueError, match="x"):
            box_mean3x3(torch.rand(3, 5))


class TestSsimMap:
    def test_identical_images_give_zero(self):
        x = torch.rand(2, 3, 9, 11)
        out = ssim_map(x, x)
        assert out.shape == (2, 1, 7, 9)
        torch.testing.assert_close(out, torch.zeros_like(out), atol=1e-6, rtol=0)

    def test_hand_computed_constant_windows(self):
        # Constant windows: variances vanish, SSIM reduces to its luminance part.
        a, b = 0.2, 0.6
        x = torch.full((1, 1, 3, 3), a, dtype=torch.float64)
        y = torch.full((1, 1, 3, 3), b, dtype=torch.float64)
        ssim = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)
        expected = torch.full((1, 1, 1, 1), (1 - ssim) / 2, dtype=torch.float64)
        torch.testing.assert_close(ssim_map(x, y), expected)

    def test_opposite_patterns_are_dissimilar_and_bounded(self):
        x = torch.rand(1, 3, 8, 8)
        out = ssim_map(x, 1 - x)
        assert out.min() >= 0 and out.max() <= 1
        assert out.mean() > 0.3

    @pytest.mark.parametrize("seed", [0, 1])
    def test_agrees_with_scikit_image_uniform_3x3_window(self, seed):
        x = _smooth_noise(3, 12, 17, seed=seed, dtype=torch.float64)
        y = (x + 0.2 * _smooth_noise(3, 12, 17, seed=seed + 10, dtype=torch.float64)).clamp(0, 1)
        _, ssim_full = structural_similarity(
            x.numpy(), y.numpy(), win_size=3, gaussian_weights=False, use_sample_covariance=False,
            data_range=1.0, K1=0.01, K2=0.03, channel_axis=0, full=True,
        )
        # scikit-image pads by reflection; its interior is exactly the "VALID" map.
        interior = torch.from_numpy(ssim_full[:, 1:-1, 1:-1])
        expected = ((1 - interior) / 2).clamp(0, 1).mean(dim=0)[None, None]
        torch.testing.assert_close(ssim_map(x[None], y[None]), expected, atol=1e-10, rtol=0)

    @pytest.mark.parametrize("noise", [0.3, 0.003])
    def test_equals_the_five_moment_formula(self, noise):
        # ssim_map pools E[x^2 + y^2] where the textbook pools E[x^2] and E[y^2]: in float32 both
        # are as close to the float64 answer, values and gradients, even for nearly equal images
        # (small noise), where the variances cancel most.
        def five_moments(x, y):
            mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
            sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
            sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
            sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
            numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
            denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
            return ((1 - numerator / denominator) / 2).clamp(0, 1).mean(dim=1, keepdim=True)

        y = _smooth_noise(2, 3, 40, 56, seed=6)
        x = (y + noise * (_smooth_noise(2, 3, 40, 56, seed=7) - 0.5)).clamp(0, 1)
        weights = torch.rand(2, 1, 38, 54, generator=torch.Generator().manual_seed(8))
        results = {}
        for name, fn, dtype in (("ref", five_moments, torch.float64), ("five", five_moments, torch.float32),
                                ("ours", ssim_map, torch.float32)):
            a = x.to(dtype).requires_grad_()
            out = fn(a, y.to(dtype))
            (grad,) = torch.autograd.grad((out * weights.to(dtype)).sum(), a)
            results[name] = (out.double(), grad.double())
        for k in range(2):  # the map, then its gradient
            ref = results["ref"][k]
            err_five = float((results["five"][k] - ref).abs().max())
            err_ours = float((results["ours"][k] - ref).abs().max())
            assert err_ours <= 2 * err_five + 1e-7 * float(ref.abs().max()), (k, err_ours, err_five)
            torch.testing.assert_close(results["ours"][k], results["five"][k], atol=3 * err_five + 1e-6, rtol=0)

    @staticmethod
    def _autograd_reference(x, y):
        # The four-moment formula as autograd differentiates it (ssim_map before its gradient
        # was written out), on torch's own avg_pool2d.
        mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
        mean_squares = F.avg_pool2d(x * x + y * y, 3, 1)
        mean_xy = F.avg_pool2d(x * y, 3, 1)
        mu_squares = mu_x * mu_x + mu_y * mu_y
        numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * (mean_xy - mu_x * mu_y) + SSIM_C2)
        denominator = (mu_squares + SSIM_C1) * (mean_squares - mu_squares + SSIM_C2)
        return ((1 - numerator / denominator) / 2).clamp(0, 1).mean(dim=1, keepdim=True)

    @pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
    @pytest.mark.parametrize("case", ["random", "nearly_equal", "opposite", "constant"])
    def test_written_out_gradient_equals_autograd(self, dtype, atol, case):
        generator = torch.Generator().manual_seed(11)
        y = torch.rand(2, 3, 12, 15, generator=generator, dtype=torch.float64)
        x = {
            "random": torch.rand(2, 3, 12, 15, generator=generator, dtype=torch.float64),
            "nearly_equal": (y + 1e-3 * torch.randn(2, 3, 12, 15, generator=generator, dtype=torch.float64)).clamp(0, 1),
            "opposite": 1 - y,
            "constant": torch.full_like(y, 0.4),
        }[case]
        weights = torch.rand(2, 1, 10, 13, generator=generator, dtype=torch.float64).to(dtype)
        results = []
        for fn in (ssim_map, self._autograd_reference):
            a, b = x.to(dtype).requires_grad_(), y.to(dtype).requires_grad_()
            out = fn(a, b)
            results.append((out, *torch.autograd.grad((out * weights).sum(), (a, b))))
        for ours, expected in zip(*results):
            torch.testing.assert_close(ours, expected, atol=atol, rtol=0)

    def test_gradient_of_either_input_alone(self):
        x = _smooth_noise(1, 3, 6, 7, seed=12, dtype=torch.float64)
        y = _smooth_noise(1, 3, 6, 7, seed=13, dtype=torch.float64)
        (grad_x,) = torch.autograd.grad(ssim_map(x.requires_grad_(), y).sum(), x)
        (grad_y,) = torch.autograd.grad(ssim_map(x.detach(), y.requires_grad_()).sum(), y)
        expected = torch.autograd.grad(self._autograd_reference(x, y).sum(), (x, y))
        torch.testing.assert_close(grad_x, expected[0], atol=1e-12, rtol=0)
        torch.testing.assert_close(grad_y, expected[1], atol=1e-12, rtol=0)

    def test_mask_weight_is_the_3x3_mean_of_the_mask(self):
        x, y = torch.rand(2, 3, 6, 7), torch.rand(2, 3, 6, 7)
        mask = (torch.rand(2, 1, 6, 7) > 0.5).float()
        torch.testing.assert_close(ssim_map(x, y, mask), ssim_map(x, y) * pool_mask(mask))

    def test_pool_mask_hand_computed(self):
        mask = torch.ones(1, 1, 3, 4)
        mask[0, 0, 1, 1] = 0.0
        torch.testing.assert_close(pool_mask(mask), torch.tensor([[[[8 / 9, 8 / 9]]]]))

    def test_float32_under_autocast_and_half_inputs(self):
        x = _smooth_noise(1, 3, 16, 16, seed=3)
        y = (x + 0.01).clamp(0, 1)
        reference = ssim_map(x.double(), y.double())
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = ssim_map(x.bfloat16(), y.bfloat16())
        assert out.dtype == torch.float32
        # Half-precision variances of nearly equal images would be mostly rounding noise; inputs
        # rounded to bfloat16 then computed in float32 stay close to the float64 answer.
        assert (out.double() - reference).abs().max() < 0.02
        assert ssim_map(x.half(), y.half()).dtype == torch.float32
        assert ssim_map(x.double(), y.double()).dtype == torch.float64

    def test_gradcheck(self):
        x = _smooth_noise(1, 2, 5, 6, seed=4, dtype=torch.float64).requires_grad_()
        y = _smooth_noise(1, 2, 5, 6, seed=5, dtype=torch.float64)
        mask = torch.ones(1, 1, 5, 6, dtype=torch.float64)
        mask[..., 0, 0] = 0
        assert torch.autograd.gradcheck(lambda a: ssim_map(a, y, mask), (x,))
        assert torch.autograd.gradcheck(lambda a, b: ssim_map(a, b, mask), (x, y.requires_grad_()))

    def test_bad_inputs_raise(self):
        with pytest.raises(ValueError, match="3x3"):
            ssim_map(torch.rand(1, 3, 2, 8), torch.rand(1, 3, 2, 8))
        with pytest.raises(ValueError, match="y"):
            ssim_map(torch.rand(1, 3, 5, 8), torch.rand(1, 1, 5, 8))
        with pytest.raises(ValueError, match="mask"):
            ssim_map(torch.rand(1, 3, 5, 8), torch.rand(1, 3, 5, 8), torch.ones(1, 1, 3, 6))
