import pytest
import torch
import torch.nn.functional as F

from vid2depth.geometry.align import align, huber_cost
from vid2depth.geometry.camera import make_intrinsics
from vid2depth.geometry.pose import pose_vec_to_mat
from vid2depth.geometry.warp import inverse_warp

H, W = 32, 96


def _scene(batch: int = 2, seed: int = 0):
    """A smooth random texture, a slanted depth (4 to 8) and the intrinsics of a 60-degree camera."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(batch, 3, H // 4, W // 4, generator=generator)
    image = F.interpolate(noise, size=(H, W), mode="bicubic", align_corners=False).clamp(0, 1)
    rows = torch.linspace(0, 1, H)[:, None].expand(H, W)
    depth = (8.0 - 4.0 * rows).expand(batch, 1, H, W).contiguous()
    f = (W / 2) / torch.tan(torch.tensor(torch.pi / 6))
    K = make_intrinsics(f, f, (W - 1) / 2, (H - 1) / 2).expand(batch, 3, 3)
    return image, depth, K


def _rendered(motion: torch.Tensor, batch: int = 2):
    """The target that `source` warped through `depth` by `motion` shows, and its inputs."""
    source, depth, K = _scene(batch)
    target, _ = inverse_warp(source, depth, pose_vec_to_mat(motion), K)
    return source, target, depth, K


def test_still_frames_stay_still():
    source, depth, K = _scene()
    found = align(source, source, depth, torch.zeros(2, 6), K, 3)
    assert found.abs().max() < 1e-4


def test_finds_a_known_motion_from_zero():
    true = torch.tensor([[0.05, -0.02, 0.2, 0.01, -0.02, 0.005], [-0.03, 0.01, 0.1, -0.005, 0.015, 0.0]])
    source, target, depth, K = _rendered(true)
    found = align(source, target, depth, torch.zeros(2, 6), K, 10)
    assert (found[:, 3:] - true[:, 3:]).abs().max() < 1e-3  # rotations, radians
    assert (found[:, :3] - true[:, :3]).abs().max() < 0.02  # translations, depth units (4 to 8 away)


def test_never_worse_than_the_start():
    true = torch.tensor([[0.05, -0.02, 0.2, 0.01, -0.02, 0.005]] * 2)
    source, target, depth, K = _rendered(true)
    # One step at a blurred coarse level moves away from the truth, where the full-resolution cost
    # is 0: the start comes back unchanged.
    found = align(source, target, depth, true, K, 1, levels=((4, 3),))
    assert huber_cost(source, target, depth, true, K).max() < 1e-6
    assert torch.equal(found, true)


def test_no_gradient_and_float32_under_autocast():
    true = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.01, 0.0]] * 2)
    source, target, depth, K = _rendered(true)
    start = torch.zeros(2, 6, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        found = align(source.bfloat16(), target.bfloat16(), depth, start, K, 5)
    assert found.dtype == torch.float32 and not found.requires_grad
    assert (found[:, 4] - 0.01).abs().max() < 2e-3


def test_bad_shapes():
    source, depth, K = _scene()
    with pytest.raises(ValueError, match="depth"):
        align(source, source, depth[:, :, :-1], torch.zeros(2, 6), K, 1)
    with pytest.raises(ValueError, match="vec"):
        align(source, source, depth, torch.zeros(2, 3), K, 1)
    with pytest.raises(ValueError, match="divisible by 4, got 30x96"):
        align(source[..., :30, :], source[..., :30, :], depth[..., :30, :], torch.zeros(2, 6), K, 1)


def test_free_components_alone_move():
    true = torch.tensor([[0.05, -0.02, 0.2, 0.01, -0.02, 0.005]] * 2)
    source, target, depth, K = _rendered(true)
    start = true.clone()
    start[:, 3:] = 0.0
    found = align(source, target, depth, start, K, 10, free=(3, 4, 5))
    assert torch.equal(found[:, :3], start[:, :3])
    assert (found[:, 3:] - true[:, 3:]).abs().max() < 1e-3
    with pytest.raises(ValueError, match="free"):
        align(source, target, depth, start, K, 1, free=(6,))
