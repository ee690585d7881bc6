from vid2depth.config import ModelConfig
from vid2depth.models import DepthNet, PoseNet, build_models


def test_build_models_follows_the_config():
    depth_net, pose_net = build_models(ModelConfig(num_frames=4, width=0.25))
    assert isinstance(depth_net, DepthNet) and isinstance(pose_net, PoseNet)
    assert pose_net.num_frames == 4
    assert depth_net.encoder[0][0][0].out_channels == 8
    assert pose_net.convs[0][0].in_channels == 12
    assert pose_net.convs[0][0].out_channels == 4
