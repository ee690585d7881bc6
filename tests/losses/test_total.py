import sys
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

import vid2depth.losses
from vid2depth.config import LossConfig
from vid2depth.geometry.camera import intrinsics_pyramid
from vid2depth.geometry.pose import invert_pose, pose_vec_to_mat
from vid2depth.geometry.warp import inverse_warp
from vid2depth.losses.photometric import SSIM_C1
from vid2depth.losses import total
from vid2depth.losses.total import compute_losses

CFG_2D = LossConfig(icp_weight=0.0)
B, H, W = 2, 32, 96

pytestmark = pytest.mark.usefixtures("one_thread")


def _disps(depth, num_frames=3, num_scales=4):
    """Per frame, per scale: constant disparity 1 / depth."""
    return [
        [torch.full((B, 1, H // 2**s, W // 2**s), 1.0 / depth) for s in range(num_scales)]
        for _ in range(num_frames)
    ]


def _sliding_scene(num_frames=3, shift_px=8, depth=4.0, focal=80.0, seed=0):
    """A textured fronto-parallel plane seen by a camera moving right.

    Camera k+1 sits `tx = shift_px * depth / focal` to the right of camera k, so
    `image_{k+1}(u) = image_k(u + shift_px)`: every frame is a window of one wide texture. A shift
    of 8 pixels stays a whole number of pixels at every scale down to 1/8, where the area-resized
    windows are again exact windows of the area-resized texture.
    """
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(B, 3, H, W + (num_frames - 1) * shift_px, generator=generator)
    texture = F.avg_pool2d(F.pad(noise, (1, 1, 1, 1), mode="replicate"), 3, 1)
    images = [texture[..., k * shift_px : k * shift_px + W] for k in range(num_frames)]
    K = torch.tensor([[focal, 0.0, (W - 1) / 2], [0.0, focal, (H - 1) / 2], [0.0, 0.0, 1.0]])
    egomotion = torch.zeros(B, num_frames - 1, 6)
    egomotion[..., 0] = shift_px * depth / focal
    return images, _disps(depth, num_frames), egomotion, K.expand(B, 3, 3)


def _weighted_sum(terms, cfg):
    ssim_weight = cfg.ssim_weight if cfg.use_ssim else 0.0
    return (
        cfg.reconstruction_weight * terms["reconstruction"]
        + ssim_weight * terms["ssim"]
        + cfg.smoothness_weight * terms["smoothness"]
        + cfg.icp_weight * terms["icp"]
    )


class TestSyntheticScene:
    def test_true_depth_and_pose_reconstruct_the_frames(self):
        images, disps, egomotion, K = _sliding_scene()
        loss, terms, visuals = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert terms["reconstruction"] < 1e-4
        assert terms["smoothness"] == 0
        mask = visuals["mask/1_from_0"]
        assert 0 < mask.mean() < 1  # the strip that left the view is masked out
        inside = mask.expand_as(images[1]).bool()
        torch.testing.assert_close(visuals["warped/1_from_0"][inside], images[1][inside], atol=1e-4, rtol=0)

    @pytest.mark.parametrize(
        "perturb",
        [
            lambda d, e: (_disps(6.0), e),  # depth 1.5 times too far
            lambda d, e: (_disps(2.5), e),  # too near
            lambda d, e: (d, -e),  # motion the wrong way round
            lambda d, e: (d, e + torch.tensor([0.0, 0.0, 0.0, 0.0, 0.02, 0.0])),  # spurious yaw
            lambda d, e: (d, e + torch.tensor([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])),  # spurious forward motion
        ],
    )
    def test_perturbed_depth_or_pose_costs_more(self, perturb):
        images, disps, egomotion, K = _sliding_scene()
        true_loss, true_terms, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        bad_disps, bad_egomotion = perturb(disps, egomotion)
        bad_loss, bad_terms, _ = compute_losses(images, bad_disps, bad_egomotion, K, CFG_2D)
        assert bad_terms["reconstruction"] > 100 * true_terms["reconstruction"]
        assert bad_terms["ssim"] > 5 * true_terms["ssim"]
        assert bad_loss > 10 * true_loss

    def test_backward_pairs_use_the_exact_inverse(self, monkeypatch):
        # With rotation and translation together, the negated vector the release used is not
        # the inverse; frame k must be rebuilt from frame k+1 with inverse(T_k_{k+1}) itself.
        import vid2depth.losses.total as total

        seen = []

        def recording_warp(src_image, tgt_depth, T_src_tgt, K):
            seen.append(T_src_tgt)
            return inverse_warp(src_image, tgt_depth, T_src_tgt, K)

        monkeypatch.setattr(total, "inverse_warp", recording_warp)
        images, disps, _, K = _sliding_scene(num_frames=2)
        egomotion = torch.tensor([0.3, -0.1, 0.2, 0.05, -0.08, 0.1]).expand(B, 1, 6).clone()
        _, _, visuals = compute_losses(images, [f[:1] for f in disps], egomotion, K, replace(CFG_2D, num_scales=1))
        assert set(visuals) == {"warped/1_from_0", "mask/1_from_0", "warped/0_from_1", "mask/0_from_1"}
        T = pose_vec_to_mat(egomotion[:, 0])
        # One warp per scale, the ordered pairs stacked on the batch axis: (1 <- 0), then (0 <- 1).
        assert len(seen) == 1 and seen[0].shape == (2 * B, 4, 4)
        forward, backward = seen[0][:B], seen[0][B:]
        torch.testing.assert_close(forward, T)
        torch.testing.assert_close(backward, invert_pose(T))
        assert not torch.allclose(backward, pose_vec_to_mat(-egomotion[:, 0]), atol=1e-3)


class TestReductions:
    def test_hand_computed_with_constant_frames_and_no_motion(self):
        # Zero motion warps each frame onto itself, every mask is 1: per scale and ordered pair the
        # reconstruction is |a - b| and the SSIM dissimilarity its luminance-only value.
        values = [0.2, 0.5, 0.6]
        images = [torch.full((B, 3, H, W), v, dtype=torch.float64) for v in values]
        disps = [[d.double() for d in frame] for frame in _disps(3.0)]
        egomotion = torch.zeros(B, 2, 6, dtype=torch.float64)
        K = torch.tensor([[50.0, 0, 47.5], [0, 50.0, 15.5], [0, 0, 1]], dtype=torch.float64).expand(B, 3, 3)
        loss, terms, _ = compute_losses(images, disps, egomotion, K, CFG_2D)

        def dissimilarity(a, b):
            return (1 - (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)) / 2

        adjacent = list(zip(values, values[1:]))
        reconstruction = 4 * sum(2 * abs(a - b) for a, b in adjacent)  # 4 scales, 2 directions
        ssim = 4 * sum(2 * dissimilarity(a, b) for a, b in adjacent)
        assert terms["reconstruction"].item() == pytest.approx(reconstruction, rel=1e-6)
        assert terms["ssim"].item() == pytest.approx(ssim, rel=1e-6)
        assert terms["smoothness"] == 0 and terms["icp"] == 0
        assert loss.item() == pytest.approx(0.85 * reconstruction + 0.15 * ssim, rel=1e-6)

    def test_smoothness_sums_frames_and_halves_per_scale(self):
        images, _, egomotion, K = _sliding_scene(num_frames=2)
        # Disparity ramps of slope 1 per pixel (at every scale), flat images: each frame's
        # smoothness at scale s is mean|d_x| = 1 plus mean|d_y| = 0, then weighted 1 / 2^s.
        flat = [torch.full_like(image, 0.5) for image in images]
        ramps = [
            [torch.arange(W // 2**s, dtype=torch.float32).expand(B, 1, H // 2**s, W // 2**s) + 1 for s in range(4)]
            for _ in range(2)
        ]
        _, terms, _ = compute_losses(flat, ramps, egomotion, K, CFG_2D)
        assert terms["smoothness"].item() == pytest.approx(2 * (1 + 1 / 2 + 1 / 4 + 1 / 8))

    def test_loss_is_the_weighted_sum_of_terms_and_of_scales(self):
        images, disps, egomotion, K = _sliding_scene()
        disps = [[d * (1 + 0.2 * torch.rand_like(d)) for d in frame] for frame in disps]
        cfg = replace(CFG_2D, reconstruction_weight=0.7, ssim_weight=0.3, smoothness_weight=0.2)
        loss, terms, _ = compute_losses(images, disps, egomotion, K, cfg)
        assert terms["smoothness"] > 0
        torch.testing.assert_close(loss.detach(), _weighted_sum(terms, cfg))
        torch.testing.assert_close(sum(terms[f"total/scale{s}"] for s in range(4)), terms["total"])
        assert all(not t.requires_grad for t in terms.values())

    def test_num_scales_limits_the_pyramid(self):
        images, disps, egomotion, K = _sliding_scene()
        one_scale = [frame[:1] for frame in disps]
        _, terms, _ = compute_losses(images, one_scale, egomotion, K, replace(CFG_2D, num_scales=1))
        assert "total/scale1" not in terms
        _, all_terms, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        torch.testing.assert_close(terms["total"], all_terms["total/scale0"])


    def test_uneven_sizes_scale_the_intrinsics_by_the_actual_factor(self, monkeypatch):
        # 30x90 halves to 15x45, 8x23, 4x12 in DepthNet; the intrinsics follow each real factor.
        import vid2depth.losses.total as total

        seen = []

        def recording_warp(src_image, tgt_depth, T_src_tgt, K):
            seen.append(K)
            return inverse_warp(src_image, tgt_depth, T_src_tgt, K)

        monkeypatch.setattr(total, "inverse_warp", recording_warp)
        sizes = [(30, 90), (15, 45), (8, 23), (4, 12)]
        images = [torch.rand(B, 3, 30, 90) for _ in range(2)]
        disps = [[torch.full((B, 1, h, w), 0.5) for h, w in sizes] for _ in range(2)]
        K = torch.tensor([[60.0, 0, 44.5], [0, 60.0, 14.5], [0, 0, 1]]).expand(B, 3, 3)
        loss, _, _ = compute_losses(images, disps, torch.zeros(B, 1, 6), K, CFG_2D)
        assert torch.isfinite(loss)
        K_3 = seen[-1][0]
        torch.testing.assert_close(K_3[0, 0], torch.tensor(60.0 * 12 / 90))
        torch.testing.assert_close(K_3[1, 2], torch.tensor((14.5 + 0.5) * 4 / 30 - 0.5))
        # Where the size divides evenly this is the pyramid's 1 / 2^s.
        torch.testing.assert_close(seen[1][0], intrinsics_pyramid(K, 2)[0, 1])  # one warp per scale


class TestSwitches:
    def test_no_ssim(self):
        images, disps, egomotion, K = _sliding_scene()
        disps = [[d * 1.3 for d in frame] for frame in disps]
        for cfg in (replace(CFG_2D, use_ssim=False), replace(CFG_2D, ssim_weight=0.0)):
            loss, terms, _ = compute_losses(images, disps, egomotion, K, cfg)
            assert terms["ssim"] == 0
            torch.testing.assert_close(loss.detach(), 0.85 * terms["reconstruction"] + 0.05 * terms["smoothness"])

    def test_no_principled_masks_counts_every_pixel(self):
        images, disps, egomotion, K = _sliding_scene()
        _, masked, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        _, unmasked, visuals = compute_losses(images, disps, egomotion, K, replace(CFG_2D, use_principled_masks=False))
        assert all(visuals[key].all() for key in visuals if key.startswith("mask/"))
        # The strip that left the view is now compared with border padding.
        assert unmasked["reconstruction"] > 100 * masked["reconstruction"]

    def test_no_smoothness(self):
        images, _, egomotion, K = _sliding_scene()
        noisy = [[torch.rand(B, 1, H // 2**s, W // 2**s) + 0.1 for s in range(4)] for _ in range(3)]
        loss, terms, _ = compute_losses(images, noisy, egomotion, K, replace(CFG_2D, smoothness_weight=0.0))
        assert terms["smoothness"] == 0
        torch.testing.assert_close(loss.detach(), 0.85 * terms["reconstruction"] + 0.15 * terms["ssim"])


class _FakeIcp:
    """Stands in for vid2depth.losses.icp: records the calls, returns fixed losses."""

    def __init__(self):
        self.calls = []

    def icp_loss(self, points_tgt, egomotion_vec, points_src, K, metric, correspondence, iterations, valid_tgt):
        self.calls.append(dict(points_tgt=points_tgt, egomotion_vec=egomotion_vec, points_src=points_src,
                               K=K, metric=metric, correspondence=correspondence, iterations=iterations,
                               valid_tgt=valid_tgt))
        transform = egomotion_vec.abs().sum() * 0 + 1.0
        return transform, points_tgt.sum() * 0 + 2.0


class TestIcpPlumbing:
    @pytest.fixture
    def fake_icp(self, monkeypatch):
        fake = _FakeIcp()
        monkeypatch.setitem(sys.modules, "vid2depth.losses.icp", fake)
        monkeypatch.setattr(vid2depth.losses, "icp", fake, raising=False)
        return fake

    def test_every_scale_and_ordered_pair_calls_icp_with_the_release_roles(self, fake_icp):
        images, _, egomotion, K = _sliding_scene()
        egomotion[..., 3:] = torch.tensor([0.01, -0.02, 0.03])
        depths = [2.0, 3.0, 4.0]
        disps = [[torch.full((B, 1, H // 2**s, W // 2**s), 1 / z) for s in range(4)] for z in depths]
        cfg = LossConfig(icp_weight=0.1, icp_metric="point_to_point", icp_correspondence="nearest", icp_iterations=3)
        loss, terms, _ = compute_losses(images, disps, egomotion, K, cfg)

        # One call per scale, the 4 ordered pairs stacked on the batch axis.
        assert len(fake_icp.calls) == 4
        assert {(c["metric"], c["correspondence"], c["iterations"]) for c in fake_icp.calls} == {
            ("point_to_point", "nearest", 3)
        }
        first = fake_icp.calls[0]
        assert first["points_tgt"].shape == (4 * B, H, W, 3)
        # Pair 0 rebuilds frame 1 from frame 0, pair 1 frame 0 from frame 1.
        forward = {k: v[:B] for k, v in first.items() if isinstance(v, torch.Tensor)}
        backward = {k: v[B : 2 * B] for k, v in first.items() if isinstance(v, torch.Tensor)}
        # points_tgt is the cloud of the frame being rebuilt, points_src that of the source frame.
        assert forward["points_tgt"][..., 2].unique().tolist() == [3.0]
        assert forward["points_src"][..., 2].unique().tolist() == [2.0]
        assert backward["points_tgt"][..., 2].unique().tolist() == [2.0]
        assert fake_icp.calls[-1]["points_tgt"].shape == (4 * B, H // 8, W // 8, 3)
        torch.testing.assert_close(forward["egomotion_vec"], egomotion[:, 0])
        torch.testing.assert_close(
            pose_vec_to_mat(backward["egomotion_vec"]), invert_pose(pose_vec_to_mat(egomotion[:, 0]))
        )
        torch.testing.assert_close(forward["K"][:, 0, 0], K[:, 0, 0])
        torch.testing.assert_close(fake_icp.calls[-1]["K"][:, 0, 0], K.repeat(4, 1, 1)[:, 0, 0] / 8)

        icp = 4 * 3 * (1 + 1 / 2 + 1 / 4 + 1 / 8)  # 4 pairs, transform 1 + residual 2, per scale
        assert terms["icp"].item() == pytest.approx(icp)
        assert terms["icp_transform"].item() == pytest.approx(icp / 3)
        assert terms["icp_residual"].item() == pytest.approx(2 * icp / 3)
        torch.testing.assert_close(loss.detach(), _weighted_sum(terms, cfg))

    def test_icp_mask_moving_passes_the_automask(self, fake_icp):
        images, disps, egomotion, K = _scene_with_a_passenger()
        _, _, visuals = compute_losses(images, disps, egomotion, K, LossConfig(icp_mask_moving=True))
        stacked = torch.cat([visuals[f"automask/{key}"] for key in ("1_from_0", "0_from_1", "2_from_1", "1_from_2")])
        torch.testing.assert_close(fake_icp.calls[0]["valid_tgt"], stacked[:, 0] > 0)
        assert not fake_icp.calls[0]["valid_tgt"][..., 10:20, 40:64].any()
        compute_losses(images, disps, egomotion, K, LossConfig())
        assert fake_icp.calls[-1]["valid_tgt"] is None

    def test_icp_is_not_imported_when_off(self, monkeypatch):
        monkeypatch.setitem(sys.modules, "vid2depth.losses.icp", None)  # importing it would fail
        images, disps, egomotion, K = _sliding_scene()
        compute_losses(images, disps, egomotion, K, CFG_2D)


@pytest.mark.parametrize("metric, correspondence", [("point_to_plane", "projective"), ("point_to_point", "nearest")])
def test_with_the_real_icp_module(metric, correspondence):
    pytest.importorskip("vid2depth.losses.icp")
    images, disps, egomotion, K = _sliding_scene()
    disps = [[(d * (1 + 0.3 * torch.rand_like(d))).requires_grad_() for d in frame] for frame in disps]
    egomotion = egomotion.clone().requires_grad_()
    cfg = LossConfig(icp_metric=metric, icp_correspondence=correspondence, icp_iterations=3)
    loss, terms, _ = compute_losses(images, disps, egomotion, K, cfg)
    assert torch.isfinite(loss) and terms["icp"] > 0
    torch.testing.assert_close(terms["icp"], terms["icp_transform"] + terms["icp_residual"])
    torch.testing.assert_close(loss.detach(), _weighted_sum(terms, cfg))
    loss.backward()
    assert egomotion.grad.abs().sum() > 0


def test_icp_first_scale_leaves_the_finer_scales_out_of_the_3d_loss():
    """`icp_first_scale=k`: ICP runs at scales k.. only, and the 3D loss is the full loss's
    per-scale terms from k on (the photometric terms do not change); the finer scales' depth
    gets no 3D-loss gradient."""
    pytest.importorskip("vid2depth.losses.icp")
    images, disps, egomotion, K = _sliding_scene()
    disps = [[(d * (1 + 0.3 * torch.rand_like(d, generator=torch.Generator().manual_seed(2)))).requires_grad_()
              for d in frame] for frame in disps]
    icp_only = LossConfig(reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0, icp_iterations=3)
    _, every, _ = compute_losses(images, disps, egomotion * 1.1, K, icp_only)
    loss, coarse, _ = compute_losses(images, disps, egomotion * 1.1, K, replace(icp_only, icp_first_scale=2))
    torch.testing.assert_close(coarse["icp"], every["total/scale2"] / icp_only.icp_weight + every["total/scale3"] / icp_only.icp_weight)
    assert coarse["total/scale0"] == 0 and coarse["total/scale1"] == 0 and coarse["total/scale2"] > 0
    gradients = torch.autograd.grad(loss, [disps[2][0], disps[2][1], disps[2][2]], allow_unused=True)
    assert all(g is None or not g.any() for g in gradients[:2])  # the 0-weighted 2D terms send zeros
    assert gradients[2] is not None and gradients[2].abs().sum() > 0
    with pytest.raises(ValueError, match="icp_first_scale"):
        LossConfig(icp_first_scale=4)


def test_the_3d_loss_sends_no_gradient_to_learned_intrinsics():
    """With `model.learn_intrinsics` K carries a gradient: the photometric terms send it one, the
    3D loss's approximate gradient (for depth and ego-motion) must not leak into it through the
    backprojection of P; the depth still gets the residuals' gradient."""
    pytest.importorskip("vid2depth.losses.icp")
    images, disps, egomotion, K = _sliding_scene()
    disps = [[(d * (1 + 0.3 * torch.rand_like(d, generator=torch.Generator().manual_seed(1)))).requires_grad_()
              for d in frame] for frame in disps]
    icp_only = LossConfig(reconstruction_weight=0.0, ssim_weight=0.0, smoothness_weight=0.0, icp_iterations=3)
    for cfg, reaches_K in ((icp_only, False), (CFG_2D, True)):
        focal = torch.ones((), requires_grad=True)
        diagonal = torch.diag(torch.tensor([1.0, 1.0, 0.0]))
        K_learned = K * (1 + diagonal * (focal - 1))  # fx, fy times `focal`
        loss, _, _ = compute_losses(images, disps, egomotion * 1.1, K_learned, cfg)
        gradients = torch.autograd.grad(loss, [focal, disps[2][0]], allow_unused=True)
        assert (gradients[0] is not None and gradients[0].abs() > 0) == reaches_K, cfg
        assert gradients[1] is not None and gradients[1].abs().sum() > 0


def test_gradients_reach_every_disparity_and_the_egomotion():
    images, disps, egomotion, K = _sliding_scene()
    disps = [[(d * 1.2).requires_grad_() for d in frame] for frame in disps]
    egomotion = egomotion.clone().requires_grad_()
    loss, _, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
    loss.backward()
    assert egomotion.grad.abs().sum() > 0
    assert all(d.grad is not None and d.grad.abs().sum() > 0 for frame in disps for d in frame)


def _drop_first_frame(im, d, e, K):
    return im[:1], d[:1], e[:, :0], K


def _drop_a_disparity_frame(im, d, e, K):
    return im, d[:2], e, K


def _short_egomotion(im, d, e, K):
    return im, d, e[:, :1], K


def _three_scales(im, d, e, K):
    return im, [f[:3] for f in d], e, K


def _one_narrow_disparity(im, d, e, K):
    d[2][1] = d[2][1][..., :-1]
    return im, d, e, K


def _grey_frame(im, d, e, K):
    return [im[0], im[1][:, :1], im[2]], d, e, K


def _one_intrinsics(im, d, e, K):
    return im, d, e, K[:1]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (_drop_first_frame, "at least 2 frames"),
        (_drop_a_disparity_frame, "disparities for 2 frames"),
        (_short_egomotion, "egomotion"),
        (_three_scales, "3 scales"),
        (_one_narrow_disparity, r"disps\[2\]\[1\]"),
        (_grey_frame, r"images\[1\]"),
        (_one_intrinsics, "K"),
    ],
)
def test_bad_inputs_raise(mutate, match):
    with pytest.raises(ValueError, match=match):
        compute_losses(*mutate(*_sliding_scene()), CFG_2D)


def test_first_disparity_must_be_at_full_resolution():
    images, disps, egomotion, K = _sliding_scene()
    with pytest.raises(ValueError, match="image size"):
        compute_losses(images, [f[1:] for f in disps], egomotion, K, replace(CFG_2D, num_scales=3))


def _off_the_solution():
    """The sliding scene with wrong depth and pose, so that every term is far from zero."""
    images, disps, egomotion, K = _sliding_scene()
    return images, [[d * 1.3 for d in frame] for frame in disps], egomotion * 0.7 + 0.01, K


@pytest.mark.parametrize("cfg", [CFG_2D, LossConfig(icp_iterations=3)], ids=["2d", "with_icp"])
def test_bf16_autocast_gives_the_float32_loss(cfg):
    # The loss is a float32 island: a caller's autocast must not run its geometry in bfloat16
    # (which moved the total by 4.5% at 128x416 before).
    inputs = _off_the_solution()
    loss, terms, _ = compute_losses(*inputs, cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss_autocast, terms_autocast, _ = compute_losses(*inputs, cfg)
    assert loss_autocast.dtype == torch.float32
    assert loss_autocast.item() == loss.item()
    assert {k: v.item() for k, v in terms_autocast.items()} == {k: v.item() for k, v in terms.items()}


def test_bf16_network_outputs_give_the_loss_of_their_float32_values():
    images, disps, egomotion, K = _off_the_solution()
    disps = [[d.bfloat16().requires_grad_() for d in frame] for frame in disps]
    egomotion = egomotion.bfloat16().requires_grad_()
    loss, _, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
    expected, _, _ = compute_losses(
        images, [[d.float() for d in frame] for frame in disps], egomotion.float(), K, CFG_2D
    )
    assert loss.dtype == torch.float32 and loss.item() == expected.item()
    loss.backward()
    assert egomotion.grad.dtype == torch.bfloat16 and disps[0][0].grad.dtype == torch.bfloat16


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_under_autocast_matches_cpu(no_tf32):
    images, disps, egomotion, K = _off_the_solution()
    cpu_loss, _, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
    cuda = lambda t: t.cuda()  # noqa: E731
    with torch.autocast("cuda", dtype=torch.float16):
        gpu_loss, terms, _ = compute_losses(
            [cuda(i) for i in images], [[cuda(d) for d in f] for f in disps], cuda(egomotion), cuda(K), CFG_2D
        )
    assert gpu_loss.dtype == torch.float32
    # Float32 on both devices (TF32 off); what is left is summation order and grid_sample's rounding.
    assert gpu_loss.item() == pytest.approx(cpu_loss.item(), rel=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_few_adam_steps_on_the_networks_lower_the_loss(seed):
    # The whole 2D objective, end to end through both networks: its gradients must be useful.
    # min(last 3) / first loss after 16 steps, seeds 0-7 (AMD EPYC Zen 3, AVX2, fp32): 0.80, 0.75,
    # 0.87, 0.75, 0.83, 0.75, 0.77, 0.64; the bound 0.95 is 9 % above the worst. (After 8 steps,
    # the old length, seed 2 reached 0.94: a bound of 0.9 then held for seed 0 by 3 %.)
    from vid2depth.models import DepthNet, PoseNet

    torch.manual_seed(seed)
    images, _, _, K = _sliding_scene()
    depth_net, pose_net = DepthNet(width=0.125), PoseNet(num_frames=3, width=0.125)
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)
    losses = []
    for _ in range(16):
        stacked = depth_net(torch.cat(images))  # scale s: (3 B, 1, h_s, w_s)
        disps = [list(frame) for frame in zip(*(d.chunk(3) for d in stacked))]
        loss, _, _ = compute_losses(images, disps, pose_net(torch.cat(images, dim=1)), K, CFG_2D)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert min(losses[-3:]) < 0.95 * losses[0], losses


def _constant_frames(values, dtype=torch.float64):
    """Constant frames with zero motion: every warp is the identity and every mask is 1."""
    images = [torch.full((B, 3, H, W), v, dtype=dtype) for v in values]
    disps = [[d.to(dtype) for d in frame] for frame in _disps(3.0, len(values))]
    egomotion = torch.zeros(B, len(values) - 1, 6, dtype=dtype)
    K = torch.tensor([[50.0, 0, 47.5], [0, 50.0, 15.5], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    return images, disps, egomotion, K


def _dissimilarity(a, b):
    return (1 - (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)) / 2


class TestMinReprojection:
    def test_hand_computed_with_constant_frames(self):
        # Frame 1's sources err by 0.3 (frame 0) and 0.1 (frame 2): the minimum takes frame 2's
        # L1 and SSIM parts, counted twice (two sources); the end frames have one source each.
        images, disps, egomotion, K = _constant_frames([0.2, 0.5, 0.6])
        _, terms, _ = compute_losses(images, disps, egomotion, K, replace(CFG_2D, min_reprojection=True))
        reconstruction = 4 * (0.3 + 2 * 0.1 + 0.1)  # 4 scales: targets 0, 1 (min, twice), 2
        ssim = 4 * (_dissimilarity(0.2, 0.5) + 3 * _dissimilarity(0.5, 0.6))
        assert terms["reconstruction"].item() == pytest.approx(reconstruction, rel=1e-6)
        assert terms["ssim"].item() == pytest.approx(ssim, rel=1e-6)
        _, paper, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert paper["reconstruction"].item() == pytest.approx(4 * 2 * (0.3 + 0.1), rel=1e-6)

    def test_the_minimum_is_taken_per_pixel(self):
        # Frame 1's left half is frame 0's, its right half frame 2's: per pixel one source matches
        # exactly, so frame 1 costs nothing, while the mean over sources would not be zero.
        generator = torch.Generator().manual_seed(3)
        a, b = (torch.rand(B, 3, H, W, generator=generator, dtype=torch.float64) for _ in range(2))
        middle = torch.cat([a[..., : W // 2], b[..., W // 2 :]], dim=-1)
        images = [a, middle, b]
        _, disps, egomotion, K = _constant_frames([0.0, 0.0, 0.0])
        cfg = replace(CFG_2D, min_reprojection=True, use_ssim=False)
        _, terms, _ = compute_losses(images, disps, egomotion, K, cfg)
        expected = 0.0
        for s in range(4):
            a_s, middle_s, b_s = (x if s == 0 else F.interpolate(x, scale_factor=0.5**s, mode="area")
                                  for x in images)
            expected += ((a_s - middle_s).abs().mean() + (b_s - middle_s).abs().mean()).item()  # the end frames
        assert terms["reconstruction"].item() == pytest.approx(expected, rel=1e-6)

    def test_one_source_per_target_is_the_papers_loss(self):
        images, disps, egomotion, K = _sliding_scene(num_frames=2)
        disps = [[d * 1.2 for d in frame] for frame in disps]
        _, terms, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        _, terms_min, _ = compute_losses(images, disps, egomotion, K, replace(CFG_2D, min_reprojection=True))
        # Equal up to SSIM's border ring: the paper's map leaves it out, the per-pixel map pads it.
        assert terms_min["reconstruction"].item() == pytest.approx(terms["reconstruction"].item(), rel=1e-6)

    def test_sources_that_err_alike_give_the_papers_loss(self):
        # Both of frame 1's sources differ from it by 0.3 (SSIM's luminance term is not a function
        # of the difference alone, so the check is on L1).
        images, disps, egomotion, K = _constant_frames([0.2, 0.5, 0.8])
        cfg = replace(CFG_2D, use_ssim=False)
        _, terms, _ = compute_losses(images, disps, egomotion, K, cfg)
        _, terms_min, _ = compute_losses(images, disps, egomotion, K, replace(cfg, min_reprojection=True))
        assert terms_min["reconstruction"].item() == pytest.approx(terms["reconstruction"].item(), rel=1e-6)

    def test_a_source_outside_the_view_is_no_candidate(self):
        # The sliding scene with true geometry: frame 1's strip that leaves frame 0's view is
        # still seen by frame 2, so the minimum never picks the masked-out (zero) error there.
        images, disps, egomotion, K = _sliding_scene()
        disps = [[d * 1.5 for d in frame] for frame in disps]  # wrong depth: nonzero errors everywhere
        _, terms, _ = compute_losses(images, disps, egomotion, K, replace(CFG_2D, min_reprojection=True))
        _, paper, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert 0.3 * paper["reconstruction"] < terms["reconstruction"] < paper["reconstruction"]

    def test_gradients_reach_the_disparities(self):
        images, disps, egomotion, K = _sliding_scene()
        disps = [[(d * 1.3).requires_grad_() for d in frame] for frame in disps]
        loss, _, _ = compute_losses(images, disps, egomotion, K, replace(CFG_2D, min_reprojection=True, automask=True))
        loss.backward()
        assert all(frame[0].grad is not None and frame[0].grad.abs().sum() > 0 for frame in disps)


def _scene_with_a_passenger(shift_px=8):
    """The sliding scene plus a patch fixed in the image in every frame (it moves with the camera)."""
    images, disps, egomotion, K = _sliding_scene(shift_px=shift_px)
    patch = torch.rand(B, 3, 10, 24, generator=torch.Generator().manual_seed(7))
    images = [image.clone() for image in images]
    for image in images:
        image[..., 10:20, 40:64] = patch
    return images, disps, egomotion, K


def _stacked_pairs(images, disps, egomotion, K):
    """Scale 0's warped sources, sources, targets and masks, stacked in pair order, and the pairs."""
    pairs = total._adjacent_pairs(egomotion)
    sources = torch.cat([images[pair.source] for pair in pairs])
    targets = torch.cat([images[pair.target] for pair in pairs])
    depth = torch.cat([total.disp_to_depth(disps[pair.target][0]) for pair in pairs])
    warped, mask = inverse_warp(sources, depth, torch.cat([pair.T_src_tgt for pair in pairs]),
                                K.repeat(len(pairs), 1, 1))
    return warped, sources, targets, mask, pairs


class TestAutomask:
    def test_masks_what_moves_with_the_camera(self):
        images, disps, egomotion, K = _scene_with_a_passenger()
        cfg = replace(CFG_2D, automask=True, use_ssim=False)
        _, terms, visuals = compute_losses(images, disps, egomotion, K, cfg)
        for key in ("1_from_0", "0_from_1", "2_from_1", "1_from_2"):
            keep, valid = visuals[f"automask/{key}"], visuals[f"mask/{key}"] > 0
            # The unwarped source matches the patch exactly; the true warp moves it by 8 pixels.
            assert (keep[..., 10:20, 40:64] == 0).all()
            static = valid.clone()
            static[..., 2:28, 24:80] = False  # away from the patch and the pixels that see it
            assert keep[static].mean() > 0.95
        _, paper, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert terms["reconstruction"] < 0.05 * paper["reconstruction"]  # the patch was all the error

    def test_hand_computed_with_a_still_camera_and_a_changing_frame(self):
        # Zero motion: warped and unwarped sources are the same image, so both errors are equal
        # and the tie-break noise decides each pixel about evenly.
        images, disps, egomotion, K = _constant_frames([0.2, 0.5, 0.6], dtype=torch.float32)
        torch.manual_seed(0)
        _, terms, visuals = compute_losses(images, disps, egomotion, K, replace(CFG_2D, automask=True))
        kept = torch.cat([v for k, v in visuals.items() if k.startswith("automask/")])
        assert 0.45 < kept.mean() < 0.55
        torch.manual_seed(0)
        _, again, _ = compute_losses(images, disps, egomotion, K, replace(CFG_2D, automask=True))
        assert again["reconstruction"] == terms["reconstruction"]  # the noise comes from torch's seeded generator

    def test_with_min_reprojection_masks_the_target_once(self):
        images, disps, egomotion, K = _scene_with_a_passenger()
        cfg = replace(CFG_2D, automask=True, min_reprojection=True, use_ssim=False)
        _, terms, visuals = compute_losses(images, disps, egomotion, K, cfg)
        # Frame 1's two pairs share frame 1's mask.
        torch.testing.assert_close(visuals["automask/1_from_0"], visuals["automask/1_from_2"])
        assert (visuals["automask/1_from_0"][..., 10:20, 40:64] == 0).all()
        _, paper, _ = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert terms["reconstruction"] < 0.05 * paper["reconstruction"]

    def test_margin_drops_ties(self):
        # A still camera and changing frames: warped and unwarped sources are the same image, so
        # monodepth2's rule keeps about half the pixels (the noise) and a margin keeps none.
        images, disps, egomotion, K = _constant_frames([0.2, 0.5, 0.6], dtype=torch.float32)
        for min_reprojection in (False, True):
            cfg = replace(CFG_2D, automask=True, automask_margin=0.1, min_reprojection=min_reprojection)
            _, terms, visuals = compute_losses(images, disps, egomotion, K, cfg)
            assert all(v.sum() == 0 for k, v in visuals.items() if k.startswith("automask/"))
            assert terms["reconstruction"] == 0 and terms["ssim"] == 0

    def test_margin_keeps_what_the_warp_explains_well_enough(self):
        # Hand-computed rule: kept where error < (1 - margin) * identity.
        images, disps, egomotion, K = _sliding_scene()
        cfg = replace(CFG_2D, automask=True, use_ssim=False)
        warped, sources, targets, mask, pairs = _stacked_pairs(images, disps, egomotion, K)
        weights = {"reconstruction": cfg.reconstruction_weight, "ssim": 0.0}
        error = total._pixel_error(warped, targets, weights, False)[0]
        identity = total._pixel_error(sources, targets, weights, False)[0]
        keep = total._photometric_terms(warped, sources, targets, mask, pairs, B, replace(cfg, automask_margin=0.3),
                                        weights, False)[2]
        torch.testing.assert_close(keep, (error < 0.7 * identity).float())  # no tie-break noise
        assert 0.5 < keep.mean() < 1

    @pytest.mark.parametrize("min_reprojection", [False, True])
    def test_passenger_whose_depth_ran_to_infinity(self, min_reprojection):
        # A passenger predicted at (nearly) infinite depth warps like no motion: the auto-mask's
        # comparison is then a coin toss (the tie-break noise), and the pixels it keeps pull the
        # depth further out. The margin (error no better than no motion) drops every one of
        # them, whatever the depth.
        images, disps, egomotion, K = _scene_with_a_passenger()
        for frame in disps:
            frame[0][..., 10:20, 40:64] = 1e-6
        cfg = replace(CFG_2D, automask=True, use_ssim=False, min_reprojection=min_reprojection)
        keys = ("1_from_0", "0_from_1", "2_from_1", "1_from_2")
        torch.manual_seed(0)
        _, _, plain = compute_losses(images, disps, egomotion, K, cfg)
        torch.manual_seed(0)
        _, _, variant = compute_losses(images, disps, egomotion, K, replace(cfg, automask_margin=0.1))
        kept = torch.stack([plain[f"automask/{key}"][..., 10:20, 40:64] for key in keys])
        assert 0.1 < kept.mean() < 0.8  # with min_reprojection, noise on the identity's side is a minimum of two
        for key in keys:
            keep, valid = variant[f"automask/{key}"], variant[f"mask/{key}"] > 0
            assert (keep[..., 10:20, 40:64] == 0).all()
            static = valid.clone()
            static[..., 2:28, 24:80] = False
            assert keep[static].mean() > 0.9  # the moving texture's identity errors are mostly large

    def test_margin_needs_a_mask_and_a_fraction_below_one(self):
        with pytest.raises(ValueError, match="automask_margin needs"):
            LossConfig(automask_margin=0.2)
        with pytest.raises(ValueError, match=r"automask_margin must be in \[0, 1\)"):
            LossConfig(automask=True, automask_margin=1.0)
        LossConfig(icp_mask_moving=True, automask_margin=0.2)

    def test_off_computes_no_mask(self):
        images, disps, egomotion, K = _scene_with_a_passenger()
        _, _, visuals = compute_losses(images, disps, egomotion, K, CFG_2D)
        assert not any(key.startswith("automask/") for key in visuals)
