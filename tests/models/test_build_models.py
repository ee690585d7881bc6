import pytest
import torch

from vid2depth.config import ModelConfig
from vid2depth.models import DepthNet, PoseNet, build_models


def test_build_models_follows_the_config():
    depth_net, pose_net = build_models(ModelConfig(num_frames=4, width=0.25))
    assert isinstance(depth_net, DepthNet) and isinstance(pose_net, PoseNet)
    assert pose_net.num_frames == 4
    assert depth_net.encoder[0][0][0].out_channels == 8
    assert pose_net.convs[0][0].in_channels == 12
    assert pose_net.convs[0][0].out_channels == 16  # model.pose_width, not model.width


def test_model_config_sets_the_pose_width_and_norm_apart_from_the_depth_net():
    depth, pose = build_models(ModelConfig(width=0.25))
    assert depth.encoder[0][0][0].out_channels == 8 and pose.convs[0][0].out_channels == 16  # pose at full width
    assert isinstance(pose.convs[0][1], torch.nn.BatchNorm2d) and isinstance(depth.encoder[0][0][1], torch.nn.BatchNorm2d)
    _, pose = build_models(ModelConfig(width=0.25, pose_width=0.5, pose_norm="none"))
    assert pose.convs[0][0].out_channels == 8 and isinstance(pose.convs[0][1], torch.nn.Identity)
    depth, pose = build_models(ModelConfig(batch_norm=False))
    assert isinstance(pose.convs[0][1], torch.nn.BatchNorm2d) and isinstance(depth.encoder[0][0][1], torch.nn.Identity)
    with pytest.raises(ValueError, match="model.pose_norm must be one of"):
        ModelConfig(pose_norm="layer")
    with pytest.raises(ValueError, match="model.pose_width must be > 0"):
        ModelConfig(pose_width=0)
