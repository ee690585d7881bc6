"""The synthetic video world: procedural textured scenes seen by a moving monocular camera.

It renders video with exact per-frame depth and camera poses, written in the training format
plus ground truth (layout: `vid2depth.data.synthetic.dataset`). Two scene kinds ("street",
"park") and three motions ("drive", "handheld", "bike") allow cross-domain experiments; the
demo trains on this world. A family of evaluation worlds (`family.py`, docs/worlds.md) draws the
camera, the car, the town, the light and the imaging from wide ranges, one world per seed.

    from vid2depth.data.synthetic import SynthSettings, generate_dataset, load_sequence
    generate_dataset("data/synth", SynthSettings(kind="street", motion="drive"), num_scenes=8)

    from vid2depth.data.synthetic import FamilySettings, family_settings, generate_family_dataset
    generate_family_dataset("data/eval_003", FamilySettings(family_settings(3), 128, 416), num_scenes=4)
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
from vid2depth.data.synthetic.family import (
    FamilySettings,
    WorldSettings,
    family_settings,
    generate_family_dataset,
    read_world,
    render_family_sequence,
)
from vid2depth.data.synthetic.render import Renderer
from vid2depth.data.synthetic.scene import SCENE_KINDS, make_scene
from vid2depth.data.synthetic.trajectory import MOTION_KINDS, MOTIONS

__all__ = [
    "FamilySettings",
    "MOTIONS",
    "MOTION_KINDS",
    "Renderer",
    "SCENE_KINDS",
    "Sequence",
    "SynthSettings",
    "WorldSettings",
    "family_settings",
    "generate_dataset",
    "generate_family_dataset",
    "load_sequence",
    "make_scene",
    "read_poses",
    "read_world",
    "render_family_sequence",
    "render_sequence",
    "write_poses",
    "write_sequence",
    "write_video",
]
