import pytest
import torch

import torch.nn.functional as F

from vid2depth.geometry.camera import backproject, invert_intrinsics, make_intrinsics, project, transform_points
from vid2depth.geometry.pose import invert_pose, pose_vec_to_mat
from vid2depth.geometry.warp import inverse_warp, pixels_to_grid, principled_mask


def _identity(batch, dtype=torch.float32):
    return torch.eye(4, dtype=dtype).expand(batch, 4, 4).clone()


def _K_unit(batch, dtype=torch.float32):
    return make_intrinsics(1.0, 1.0, 0.0, 0.0, dtype=dtype).expand(batch, 3, 3).clone()


@pytest.mark.parametrize("batch", [1, 3])
def test_identity_pose_returns_source_exactly(batch):
    image = torch.rand(batch, 3, 6, 9)
    depth = torch.rand(batch, 1, 6, 9) * 5 + 1
    K = make_intrinsics(8.0, 8.0, 4.0, 3.0).expand(batch, 3, 3)
    warped, mask = inverse_warp(image, depth, _identity(batch), K)
    assert mask.shape == (batch, 1, 6, 9)
    assert mask.all()
    torch.testing.assert_close(warped, image, atol=1e-5, rtol=0)


def test_unit_translation_shifts_one_pixel():
    # Unit depth, f = 1: a point of the target at pixel u sits at x = u; the source camera is one
    # unit to the left of the target (T_src_tgt translates by +1 in x), so it sees it at u + 1.
    image = torch.arange(5.0).expand(1, 1, 3, 5).clone()  # column index as intensity
    depth = torch.ones(1, 1, 3, 5)
    T = _identity(1)
    T[0, 0, 3] = 1.0
    warped, mask = inverse_warp(image, depth, T, _K_unit(1))
    assert mask[0, 0, 0].tolist() == [1.0, 1.0, 1.0, 1.0, 0.0]
    assert warped[0, 0, 0, :4].tolist() == [1.0, 2.0, 3.0, 4.0]


def test_mask_excludes_points_behind_camera():
    image = torch.rand(1, 3, 4, 4)
    depth = torch.ones(1, 1, 4, 4)
    T = _identity(1)
    T[0, 2, 3] = -2.0  # every point ends up at z = -1
    _, mask = inverse_warp(image, depth, T, make_intrinsics(2.0, 2.0, 1.5, 1.5).unsqueeze(0))
    assert not mask.any()


def test_mask_boundaries_inclusive():
    pixels = torch.tensor([[[[0.0, 0.0], [3.0, 2.0], [3.01, 1.0], [-0.01, 1.0]]]])
    mask = principled_mask(pixels, torch.ones(1, 1, 4, dtype=torch.bool), height=3, width=4)
    assert mask[0, 0, 0].tolist() == [1.0, 1.0, 0.0, 0.0]


def test_grid_normalisation_corners():
    pixels = torch.tensor([[[[0.0, 0.0], [9.0, 4.0]]]])
    grid = pixels_to_grid(pixels, height=5, width=10)
    assert grid[0, 0].tolist() == [[-1.0, -1.0], [1.0, 1.0]]


def test_forward_backward_consistency():
    # Warping with T and then with its exact inverse of a fronto-parallel plane returns the image
    # in the part of the view both cameras see.
    torch.manual_seed(0)
    image = torch.rand(1, 1, 1, 40).expand(1, 1, 20, 40).clone()
    depth = torch.full((1, 1, 20, 40), 4.0)
    K = make_intrinsics(20.0, 20.0, 19.5, 9.5).unsqueeze(0)
    T = pose_vec_to_mat(torch.tensor([[0.4, 0.0, 0.0, 0.0, 0.0, 0.0]]))
    once, mask1 = inverse_warp(image, depth, T, K)
    twice, mask2 = inverse_warp(once, depth, invert_pose(T), K)
    both = (mask2 > 0) & (inverse_warp(mask1, depth, invert_pose(T), K)[0] > 0.999)
    torch.testing.assert_close(twice[both], image[both], atol=1e-4, rtol=0)


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_equals_backproject_transform_project(dtype, atol):
    # inverse_warp folds the three steps into one matrix; the composition is the reference,
    # values, mask and the gradients by depth, pose and intrinsics. A smooth image keeps the
    # float32 comparison away from the kinks of bilinear sampling at pixel borders.
    generator = torch.Generator().manual_seed(3)
    rows = torch.linspace(0, 3, 12, dtype=torch.float64)[:, None]
    cols = torch.linspace(0, 5, 17, dtype=torch.float64)[None, :]
    image = torch.stack([torch.sin(rows + cols), torch.cos(rows - 0.5 * cols)]).expand(2, 2, 12, 17)
    depth = 2 + 3 * torch.rand(2, 1, 12, 17, generator=generator, dtype=torch.float64)
    vec = 0.05 * torch.randn(2, 6, generator=generator, dtype=torch.float64)
    K = torch.stack([make_intrinsics(14.0, 13.0, 8.2, 5.4, dtype=torch.float64),
                     make_intrinsics(9.0, 9.5, 7.9, 6.1, dtype=torch.float64)])

    def composed(src_image, tgt_depth, T_src_tgt, K):
        points = transform_points(T_src_tgt, backproject(tgt_depth, invert_intrinsics(K)))
        pixels, in_front = project(points, K)
        grid = pixels_to_grid(pixels, 12, 17)
        warped = F.grid_sample(src_image, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return warped, principled_mask(pixels, in_front, 12, 17)

    results = []
    for fn in (inverse_warp, composed):
        inputs = [t.to(dtype).requires_grad_() for t in (image, depth, vec, K)]
        warped, mask = fn(inputs[0], inputs[1], pose_vec_to_mat(inputs[2]), inputs[3])
        grads = torch.autograd.grad((warped * mask).sum(), inputs)
        results.append((warped, mask, *grads))
    assert results[0][1].sum() > 100  # most pixels stay inside
    for ours, expected in zip(*results):
        torch.testing.assert_close(ours, expected, atol=atol * max(1.0, float(expected.detach().abs().max())), rtol=0)


def test_gradcheck():
    torch.manual_seed(0)
    image = torch.rand(2, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    depth = (torch.rand(2, 1, 4, 5, dtype=torch.float64) + 2).requires_grad_()
    vec = (torch.randn(2, 6, dtype=torch.float64) * 0.05).requires_grad_()
    K = make_intrinsics(3.0, 3.0, 2.0, 1.5, dtype=torch.float64).expand(2, 3, 3)

    def f(img, d, v):
        return inverse_warp(img, d, pose_vec_to_mat(v), K)[0]

    assert torch.autograd.gradcheck(f, (image, depth, vec), atol=1e-6)


def test_bad_shapes():
    with pytest.raises(ValueError, match="tgt_depth"):
        inverse_warp(torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 5), _identity(1), _K_unit(1))
    with pytest.raises(ValueError, match="T_src_tgt"):
        inverse_warp(torch.rand(2, 3, 4, 4), torch.rand(2, 1, 4, 4), _identity(1), _K_unit(2))
