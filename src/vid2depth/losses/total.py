"""The training objective: every term, at every scale, for every adjacent pair in both directions.

    L = sum_s  alpha L_rec^s + omega L_ssim^s + gamma L_sm^s / 2^s + beta L_3D^s / 2^s

(the paper's eq. 6 with the release's reductions). For frames `0 .. N-1` and each adjacent pair
`(k, k+1)`, frame `k+1` is rebuilt from frame `k` with `T_k_{k+1}` and frame `k` from frame
`k+1` with its inverse.

Two options from monodepth2 (Godard et al., "Digging Into Self-Supervised Monocular Depth
Estimation", ICCV 2019) make the photometric terms robust to occlusion and to what moves; both
are off by default (the paper's loss):

- `min_reprojection`: per target frame and pixel, only the source frame with the smallest error
  `e = alpha L1 + omega SSIM` counts (the L1 and SSIM terms report that source's parts). A
  3-frame snippet's middle frame has two sources; an end frame has one, so its minimum is that
  source's error. A target's minimum map counts as many times as it has sources, so with one
  source per target, or sources that err alike, the terms equal the paper's.
- `automask`: a pixel counts only where `e(warped source)` < `e(unwarped source) + noise`, the
  noise N(0, 1e-5^2) breaking ties (a still camera). With `min_reprojection` both sides are minima
  over the target's sources, as monodepth2; without it the rule applies to each pair. monodepth2
  keeps the identity error's value at a masked pixel (the minimum over both kinds); here the
  pixel counts as zero, which changes the loss by a constant without gradient.
  `automask_margin` (not monodepth2's) asks the warp to beat no motion by that fraction of the
  identity error, so a pixel whose warp is no better than no motion (a car at infinite depth, a
  tie) is dropped, not kept half the time and pulled further out; it needs no tie-break noise.

SSIM's map covers (H-2) x (W-2) window centres; for the per-pixel error it is edge-padded back
to H x W (a border pixel takes its nearest window's value; monodepth2 reflection-pads the images).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from vid2depth.config import LossConfig
from vid2depth.geometry.camera import backproject, invert_intrinsics, scale_intrinsics
from vid2depth.geometry.pose import invert_pose, mat_to_pose_vec, pose_vec_to_mat
from vid2depth.geometry.precision import float32_island
from vid2depth.geometry.shapes import check_shape
from vid2depth.geometry.warp import inverse_warp
from vid2depth.losses.photometric import reconstruction_map, ssim_map
from vid2depth.losses.smoothness import smoothness_map
from vid2depth.models.depth_net import disp_to_depth

TERMS = ("reconstruction", "ssim", "smoothness", "icp")

AUTOMASK_NOISE = 1e-5
"""Standard deviation of the Gaussian noise added to the identity error (monodepth2's tie-break)."""


@dataclass(frozen=True)
class _Pair:
    """Rebuild frame `target` from frame `source` through `T_src_tgt`."""

    source: int
    target: int
    T_src_tgt: torch.Tensor  # (B, 4, 4)
    egomotion_vec: torch.Tensor  # (B, 6), the pose vector of T_src_tgt


def _adjacent_pairs(egomotion: torch.Tensor) -> list[_Pair]:
    pairs = []
    for k in range(egomotion.shape[1]):
        vec = egomotion[:, k]
        T_k_next = pose_vec_to_mat(vec)
        # The exact inverse: the release negated the 6-vector instead, which is only a first-order
        # approximation of the inverse (it ignores that R^-1 t != t and that Euler angles do not
        # simply negate).
        T_next_k = invert_pose(T_k_next)
        pairs.append(_Pair(k, k + 1, T_k_next, vec))
        pairs.append(_Pair(k + 1, k, T_next_k, mat_to_pose_vec(T_next_k)))
    return pairs


def _check_inputs(
    images: list[torch.Tensor],
    disps: list[list[torch.Tensor]],
    egomotion: torch.Tensor,
    K: torch.Tensor,
    num_scales: int,
) -> dict[str, int]:
    num_frames = len(images)
    if num_frames < 2:
        raise ValueError(f"compute_losses needs at least 2 frames, got {num_frames}")
    if len(disps) != num_frames:
        raise ValueError(f"got {num_frames} images but disparities for {len(disps)} frames")
    dims = check_shape(images[0], ("B", 3, "H", "W"), "images[0]")
    for i, image in enumerate(images):
        check_shape(image, ("B", 3, "H", "W"), f"images[{i}]", dims)
    check_shape(egomotion, ("B", num_frames - 1, 6), "egomotion", dims)
    check_shape(K, ("B", 3, 3), "K", dims)
    for i, frame_disps in enumerate(disps):
        if len(frame_disps) < num_scales:
            raise ValueError(
                f"disps[{i}] has {len(frame_disps)} scales, the loss config asks for {num_scales}"
            )
    for s in range(num_scales):
        size = check_shape(disps[0][s], (dims["B"], 1, "h", "w"), f"disps[0][{s}]")
        for i in range(1, num_frames):
            check_shape(disps[i][s], (dims["B"], 1, "h", "w"), f"disps[{i}][{s}]", size)
        if s == 0 and (size["h"], size["w"]) != (dims["H"], dims["W"]):
            raise ValueError(
                f"disps[*][0] must be at the image size {dims['H']}x{dims['W']}, "
                f"got {size['h']}x{size['w']}"
            )
    return dims


def _pixel_error(
    image: torch.Tensor, target: torch.Tensor, weights: dict[str, float], use_ssim: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Unmasked per-pixel error `e = alpha L1 + omega SSIM` of `image` against `target`, and its parts.

    Returns e, L1 and SSIM (None when off), each `(B, 1, H, W)`; SSIM's `(H-2, W-2)` map is
    edge-padded to the pixel grid (see the module docstring).
    """
    l1 = reconstruction_map(image, target)
    if not use_ssim:
        return weights["reconstruction"] * l1, l1, None
    dssim = F.pad(ssim_map(image, target), (1, 1, 1, 1), mode="replicate")
    return weights["reconstruction"] * l1 + weights["ssim"] * dssim, l1, dssim


def _photometric_terms(
    warped: torch.Tensor,
    sources: torch.Tensor,
    targets: torch.Tensor,
    mask: torch.Tensor,
    pairs: list[_Pair],
    batch: int,
    cfg: LossConfig,
    weights: dict[str, float],
    use_ssim: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The reconstruction and SSIM terms of one scale (module docstring), and the auto-mask.

    Args:
        warped, sources, targets: `(P * B, 3, h, w)`, the ordered pairs stacked in `pairs` order.
        mask: `(P * B, 1, h, w)` principled masks (all ones when they are off).
    Returns:
        the two terms (scalars, summed over pairs as the paper's) and the auto-mask `(P * B, 1,
        h, w)` in {0, 1} (1 = the warp explains the pixel better than no motion; with
        `min_reprojection` the target frame's mask, repeated for each of its pairs), or None where
        neither `automask` nor `icp_mask_moving` asks for it.
    """
    num_pairs = len(pairs)
    want_automask = cfg.automask or cfg.icp_mask_moving
    if not (cfg.min_reprojection or want_automask):
        ssim = num_pairs * ssim_map(warped, targets, mask).mean() if use_ssim else mask.new_zeros(())
        return num_pairs * reconstruction_map(warped, targets, mask).mean(), ssim, None
    error, l1, dssim = _pixel_error(warped, targets, weights, use_ssim)
    identity = None
    if want_automask:
        identity, _, _ = _pixel_error(sources, targets, weights, use_ssim)
        # With a margin there are no ties to break: error == identity is dropped.
        if not cfg.automask_margin:
            identity = identity + AUTOMASK_NOISE * torch.randn_like(identity)
    if not cfg.min_reprojection:
        keep = (error < (1 - cfg.automask_margin) * identity).to(mask.dtype)
        counted = mask * keep if cfg.automask else mask
        ssim = num_pairs * ssim_map(warped, targets, counted).mean() if use_ssim else mask.new_zeros(())
        return num_pairs * reconstruction_map(warped, targets, counted).mean(), ssim, keep

    reconstruction = ssim = mask.new_zeros(())
    keep = torch.ones_like(mask) if want_automask else None
    for target in sorted({pair.target for pair in pairs}):
        index = [i for i, pair in enumerate(pairs) if pair.target == target]

        def stacked(x: torch.Tensor) -> torch.Tensor:
            return torch.stack([x[i * batch : (i + 1) * batch] for i in index])  # (n, B, 1, h, w)

        valid = stacked(mask) > 0
        # A source whose warp leaves the image there is no candidate for the minimum.
        best = torch.where(valid, stacked(error), error.new_tensor(float("inf"))).argmin(dim=0, keepdim=True)

        def chosen(x: torch.Tensor) -> torch.Tensor:
            return stacked(x).gather(0, best)[0]  # (B, 1, h, w)

        counted = valid.any(dim=0).to(mask.dtype)
        if want_automask:
            target_keep = (chosen(error) < (1 - cfg.automask_margin) * stacked(identity).min(dim=0).values).to(mask.dtype)
            for i in index:
                keep[i * batch : (i + 1) * batch] = target_keep
            if cfg.automask:
                counted = counted * target_keep
        reconstruction = reconstruction + len(index) * (chosen(l1) * counted).mean()
        if use_ssim:
            ssim = ssim + len(index) * (chosen(dssim) * counted).mean()
    return reconstruction, ssim, keep


@float32_island
def compute_losses(
    images: list[torch.Tensor],
    disps: list[list[torch.Tensor]],
    egomotion: torch.Tensor,
    K: torch.Tensor,
    cfg: LossConfig,
    icp_egomotion: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The weighted training loss and its parts.

    Args:
        images: N frames `(B, 3, H, W)` in `[0, 1]`, in sequence order, full resolution.
        disps: per frame, the disparities per scale as `DepthNet` returns them; scale `s` is
            `(B, 1, h_s, w_s)` with scale 0 at `H x W`. Only the first `cfg.num_scales` are used.
        egomotion: `(B, N - 1, 6)`; vector `k` is `T_k_{k+1}` (as `PoseNet` returns it).
        K: `(B, 3, 3)` intrinsics of the full-resolution frames.
        cfg: weights and switches.
        icp_egomotion: the same motions as `egomotion` for the 3D loss, whose gradient must not
            reach what `egomotion` carries besides the network's motion (the learned focal length
            with `model.focal_relative_motion`); default `egomotion`.
    Returns:
        loss: scalar, `sum_t weight_t * terms[t]` over the terms that are on.
        terms: detached scalars. `reconstruction`, `ssim`, `smoothness`, `icp` are the unweighted
            sums over scales, pairs (and frames, for smoothness), each already carrying its
            `1 / 2^s` where the loss has one; terms that are off are 0. Also `icp_transform`,
            `icp_residual` (when ICP is on), `total` (= loss) and `total/scale{s}`.
        visuals: detached images at scale 0 for each ordered pair `j <- i`:
            `warped/{j}_from_{i}` `(B, 3, H, W)` and `mask/{j}_from_{i}` `(B, 1, H, W)`.

    Per scale, images are area-resized to the disparity size and the intrinsics rescaled by the
    exact pixel-centre rule; reductions are plain means over all pixels, so masked-out pixels
    count as zero (as the release).
    """
    dims = _check_inputs(images, disps, egomotion, K, cfg.num_scales)
    use_ssim = cfg.use_ssim and cfg.ssim_weight > 0
    use_smoothness = cfg.smoothness_weight > 0
    weights = {
        "reconstruction": cfg.reconstruction_weight,
        "ssim": cfg.ssim_weight if use_ssim else 0.0,
        "smoothness": cfg.smoothness_weight,
        "icp": cfg.icp_weight,
    }
    if cfg.use_icp:
        # Imported here so that 2D-only training works without the ICP module.
        icp = importlib.import_module("vid2depth.losses.icp")

    pairs = _adjacent_pairs(egomotion)
    icp_pairs = pairs if icp_egomotion is None else _adjacent_pairs(icp_egomotion)
    zero = egomotion.new_zeros(())
    sums = {name: zero for name in (*TERMS, "icp_transform", "icp_residual")}
    loss = zero
    terms: dict[str, torch.Tensor] = {}
    visuals: dict[str, torch.Tensor] = {}
    for s in range(cfg.num_scales):
        height, width = disps[0][s].shape[-2:]
        # (width / W) equals 1 / 2^s whenever the size divides evenly; otherwise it is the exact
        # factor of the resize that actually happened.
        K_s = scale_intrinsics(K, width / dims["W"], height / dims["H"])
        images_s = [
            image if s == 0 else F.interpolate(image, size=(height, width), mode="area") for image in images
        ]
        depths_s = [disp_to_depth(frame_disps[s]) for frame_disps in disps]
        per_scale = {name: zero for name in (*TERMS, "icp_transform", "icp_residual")}

        if use_smoothness:
            for frame_disps, image in zip(disps, images_s):
                smooth_x, smooth_y = smoothness_map(frame_disps[s], image, cfg.normalize_smoothness)
                per_scale["smoothness"] = per_scale["smoothness"] + (smooth_x.mean() + smooth_y.mean()) / 2**s

        icp_here = cfg.use_icp and s >= cfg.icp_first_scale
        if icp_here:
            # The 3D loss's approximate gradient is for the depth and the ego-motion, never the
            # camera (the paper's, `vid2depth.losses.icp`): with `model.learn_intrinsics` the
            # residuals' gradient on P would otherwise reach the learned K through this
            # backprojection, and it pushes the focal length shorter (docs/findings.md, "Learned
            # intrinsics").
            K_inv_s = invert_intrinsics(K_s).detach()
            points_s = [backproject(depth, K_inv_s) for depth in depths_s]  # (B, h, w, 3) each

        # Every ordered pair at once: the pairs are stacked on the batch axis, (P * B, ...), so
        # the warp and ICP run once per scale rather than once per pair. Each term is the sum
        # over pairs of the pair's mean, i.e. P times the mean over the stack.
        num_pairs, batch = len(pairs), K.shape[0]
        sources = torch.cat([images_s[pair.source] for pair in pairs])
        targets = torch.cat([images_s[pair.target] for pair in pairs])
        T_src_tgt = torch.cat([pair.T_src_tgt for pair in pairs])
        K_stack = K_s.repeat(num_pairs, 1, 1)
        warped, mask = inverse_warp(sources, torch.cat([depths_s[pair.target] for pair in pairs]), T_src_tgt, K_stack)
        if not cfg.use_principled_masks:
            mask = torch.ones_like(mask)
        per_scale["reconstruction"], per_scale["ssim"], keep = _photometric_terms(
            warped, sources, targets, mask, pairs, batch, cfg, weights, use_ssim
        )
        if icp_here:
            # The release: P = cloud of the target frame j, moved by the ego-motion i <- j
            # that the warp used, then aligned to Q = cloud of the source frame i.
            transform_loss, residual_loss = icp.icp_loss(
                points_tgt=torch.cat([points_s[pair.target] for pair in pairs]),
                egomotion_vec=torch.cat([pair.egomotion_vec for pair in icp_pairs]),
                points_src=torch.cat([points_s[pair.source] for pair in pairs]),
                K=K_stack,
                metric=cfg.icp_metric,
                correspondence=cfg.icp_correspondence,
                iterations=cfg.icp_iterations,
                valid_tgt=keep[:, 0] > 0 if cfg.icp_mask_moving else None,
            )
            per_scale["icp_transform"] = num_pairs * transform_loss / 2**s
            per_scale["icp_residual"] = num_pairs * residual_loss / 2**s
        if s == 0:
            for index, pair in enumerate(pairs):
                key = f"{pair.target}_from_{pair.source}"
                visuals[f"warped/{key}"] = warped[index * batch : (index + 1) * batch].detach()
                visuals[f"mask/{key}"] = mask[index * batch : (index + 1) * batch].detach()
                if keep is not None:
                    visuals[f"automask/{key}"] = keep[index * batch : (index + 1) * batch].detach()

        per_scale["icp"] = per_scale["icp_transform"] + per_scale["icp_residual"]
        scale_loss = sum((weights[name] * per_scale[name] for name in TERMS), zero)
        terms[f"total/scale{s}"] = scale_loss.detach()
        loss = loss + scale_loss
        sums = {name: sums[name] + per_scale[name] for name in sums}

    for name in TERMS:
        terms[name] = sums[name].detach()
    if cfg.use_icp:
        terms["icp_transform"] = sums["icp_transform"].detach()
        terms["icp_residual"] = sums["icp_residual"].detach()
    terms["total"] = loss.detach()
    return loss, terms, visuals
