import math

import pytest
import torch

from vid2depth.losses.smoothness import smoothness_map

pytestmark = pytest.mark.usefixtures("one_thread")


def test_hand_computed_on_a_flat_image():
    disp = torch.tensor([[[[0.0, 1.0, 3.0], [0.5, 0.5, 0.5]]]])
    image = torch.full((1, 3, 2, 3), 0.4)
    smooth_x, smooth_y = smoothness_map(disp, image)
    torch.testing.assert_close(smooth_x, torch.tensor([[[[1.0, 2.0], [0.0, 0.0]]]]))
    torch.testing.assert_close(smooth_y, torch.tensor([[[[0.5, 0.5, 2.5]]]]))


def test_image_edges_damp_the_penalty():
    disp = torch.tensor([[[[0.0, 1.0, 2.0]]]])
    image = torch.zeros(1, 3, 1, 3)
    image[..., 2] = torch.tensor([0.3, 0.6, 0.9])[:, None]  # mean |d_x I| of 0.6 at the step
    smooth_x, smooth_y = smoothness_map(disp, image)
    torch.testing.assert_close(smooth_x, torch.tensor([[[[1.0, math.exp(-0.6)]]]]))
    assert smooth_y.shape == (1, 1, 0, 3)


@pytest.mark.parametrize("batch", [1, 2])
def test_constant_disparity_is_free_and_shapes(batch):
    smooth_x, smooth_y = smoothness_map(torch.full((batch, 1, 4, 6), 0.3), torch.rand(batch, 3, 4, 6))
    assert smooth_x.shape == (batch, 1, 4, 5) and smooth_y.shape == (batch, 1, 3, 6)
    assert not smooth_x.any() and not smooth_y.any()


def test_gradcheck():
    disp = (torch.rand(2, 1, 4, 5, dtype=torch.float64) + 0.1).requires_grad_()
    image = torch.rand(2, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda d, i: tuple(m.sum() for m in smoothness_map(d, i)), (disp, image)
    )


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="image"):
        smoothness_map(torch.rand(1, 1, 4, 4), torch.rand(1, 3, 4, 5))
    with pytest.raises(ValueError, match="disp"):
        smoothness_map(torch.rand(1, 2, 4, 4), torch.rand(1, 3, 4, 4))
