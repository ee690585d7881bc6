"""The synthetic video world: procedural textured scenes seen by a moving monocular camera.

It renders video with exact per-frame depth and camera poses, written in the training format
plus ground truth (layout: `vid2depth.data.synthetic.dataset`). Two scene kinds ("street",
"park") and three motions ("drive", "handheld", "bike") allow cross-domain experiments.

    from vid2depth.data.synthetic import SynthSettings, generate_dataset, load_sequence
    generate_dataset("data/synth", SynthSettings(kind="street", motion="drive"), num_scenes=8)
"""

from vid2depth.data.synthetic.dataset import (
    Sequence,
    SynthSettings,
    generate_dataset,
    load_sequence,
    read_poses,
    render_sequence,
    write_poses,
    write_sequence,
    write_video,
)
from vid2depth.data.synthetic.render import Renderer
from vid2depth.data.synthetic.scene import SCENE_KINDS, make_scene
from vid2depth.data.synthetic.trajectory import MOTION_KINDS, MOTIONS

__all__ = [
    "MOTIONS",
    "MOTION_KINDS",
    "Renderer",
    "SCENE_KINDS",
    "Sequence",
    "SynthSettings",
    "generate_dataset",
    "load_sequence",
    "make_scene",
    "read_poses",
    "render_sequence",
    "write_poses",
    "write_sequence",
    "write_video",
]
