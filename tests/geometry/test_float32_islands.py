"""Float32 islands: geometry gives its float32 result whatever the caller's autocast or input dtype."""

import pytest
import torch

from vid2depth.geometry.camera import backproject, invert_intrinsics, make_intrinsics, project, transform_points
from vid2depth.geometry.icp import icp
from vid2depth.geometry.pose import compose_poses, invert_pose, pose_vec_to_mat, so3_exp
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.warp import inverse_warp

B, H, W = 2, 12, 40


def _K():
    return make_intrinsics(35.0, 33.0, (W - 1) / 2, (H - 1) / 2).expand(B, 3, 3).clone()


def _depth():
    generator = torch.Generator().manual_seed(0)
    return 20 + 30 * torch.rand(B, 1, H, W, generator=generator)


def _pose():
    vec = torch.tensor([[0.31, -0.12, 1.7, 0.05, -0.21, 0.13], [-0.4, 0.2, 0.9, -0.11, 0.07, 0.3]])
    return pose_vec_to_mat(vec)


def _points():
    return backproject(_depth(), invert_intrinsics(_K()))


def _image():
    return torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(1))


# Each case: a function and a builder of its float32 inputs. The values are far from small
# integers so that bfloat16's 8-bit mantissa visibly changes every matrix product.
CASES = {
    "backproject": (backproject, lambda: (_depth(), invert_intrinsics(_K()))),
    "project": (lambda p, K: project(p, K)[0], lambda: (_points(), _K())),
    "transform_points": (transform_points, lambda: (_pose(), _points())),
    "pose_vec_to_mat": (pose_vec_to_mat, lambda: (torch.tensor([[0.31, -0.12, 1.7, 0.05, -0.21, 0.13]] * B),)),
    "invert_pose": (invert_pose, lambda: (_pose(),)),
    "compose_poses": (compose_poses, lambda: (_pose(), invert_pose(_pose().flip(0)))),
    "so3_exp": (so3_exp, lambda: (torch.tensor([[0.3, -1.1, 0.7], [1.9, 0.2, -0.4]]),)),
    "inverse_warp": (
        lambda *a: torch.cat(inverse_warp(*a), dim=1),
        lambda: (_image(), _depth(), _pose(), _K()),
    ),
    "icp": (
        lambda P, Q, K: icp(P, Q, K, iterations=3).transform,
        lambda: (transform_points(pose_vec_to_mat(torch.tensor([[0.02, 0, 0.05, 0, 0.01, 0]] * B)), _points()), _points(), _K()),
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bf16_autocast_gives_the_float32_result(name):
    function, inputs = CASES[name]
    args = inputs()
    expected = function(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = function(*args)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(CASES))
def test_half_inputs_are_computed_in_float32(name):
    function, inputs = CASES[name]
    args = [a.bfloat16() for a in inputs()]
    got = function(*args)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, function(*[a.float() for a in args]), rtol=0, atol=0)


@pytest.mark.parametrize("name", sorted(CASES))
def test_float64_stays_float64(name):
    function, inputs = CASES[name]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert function(*[a.double() for a in inputs()]).dtype == torch.float64


def test_gradients_reach_half_inputs_in_their_dtype():
    depth = _depth().bfloat16().requires_grad_()
    backproject(depth, invert_intrinsics(_K())).sum().backward()
    assert depth.grad.dtype == torch.bfloat16 and torch.isfinite(depth.grad.float()).all()


def test_island_restores_autocast_and_reaches_nested_lists():
    seen = {}

    @float32_island
    def probe(tensors, scale=None):
        seen["autocast"] = torch.is_autocast_enabled("cpu")
        seen["dtypes"] = [tensors[0].dtype, tensors[1][0].dtype, scale.dtype]
        return tensors[0]

    half = torch.ones(2, dtype=torch.float16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        probe((half, [half.bfloat16()]), scale=half)
        assert torch.is_autocast_enabled("cpu")
    assert seen == {"autocast": False, "dtypes": [torch.float32, torch.float32, torch.float32]}


def test_meta_tensors_pass_through():
    # Shape-only runs: the meta device has no autocast to turn off.
    out = backproject(_depth().to("meta"), invert_intrinsics(_K()).to("meta"))
    assert out.device.type == "meta" and out.shape == (B, H, W, 3)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", sorted(CASES))
def test_cuda_fp16_autocast_gives_the_float32_result(name):
    function, inputs = CASES[name]
    args = [a.cuda() for a in inputs()]
    expected = function(*args)
    with torch.autocast("cuda", dtype=torch.float16):
        got = function(*args)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected, rtol=0, atol=0)
