"""The two networks: `DepthNet` (one image to four disparities) and `PoseNet` (a frame stack to
the motions between neighbours)."""

from __future__ import annotations

from vid2depth.config import ModelConfig
from vid2depth.models.depth_net import DepthNet, disp_to_depth
from vid2depth.models.pose_net import PoseNet

__all__ = ["DepthNet", "PoseNet", "build_models", "disp_to_depth"]


def build_models(cfg: ModelConfig) -> tuple[DepthNet, PoseNet]:
    """Both networks as the model config describes them, freshly initialised."""
    return (
        DepthNet(width=cfg.width, batch_norm=cfg.batch_norm),
        PoseNet(
            num_frames=cfg.num_frames,
            width=cfg.pose_width,
            norm=cfg.pose_norm,
            learn_intrinsics=cfg.learn_intrinsics,
            focal_relative_motion=cfg.motion_is_focal_relative,
            intrinsics_head=cfg.intrinsics_head,
            square_pixels=cfg.square_pixels,
            motion_features=cfg.pose_input,
            motion_model=cfg.motion_model,
            constant_speed=cfg.constant_speed,
            travel_offset=cfg.travel_offset,
            learn_mount=cfg.learn_mount,
            mount_axes=cfg.mount_axes,
        ),
    )
