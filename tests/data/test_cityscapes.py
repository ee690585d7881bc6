import json

import numpy as np
import pytest
from kitti_fixtures import moving_frame, texture
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import DataConfig
from vid2depth.data.cityscapes import prepare_cityscapes, read_camera_json
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import ExampleRef, read_example_image, read_intrinsics, read_split
from vid2depth.data.prepare import PrepareSettings

HEIGHT, WIDTH = 32, 64  # 1/32 of Cityscapes' 1024x2048
# Aachen's camera, scaled by 1/32 like the images.
INTRINSIC = {"fx": 2262.52 / 32, "fy": 2265.3017905988554 / 32, "u0": 1096.98 / 32, "v0": 513.137 / 32}
SETTINGS = PrepareSettings(height=12, width=32, workers=1)


def make_cityscapes(root, snippets, split="train", camera_for=None):
    """`leftImg8bit_sequence/SPLIT/CITY/CITY_SEQ_FRAME_leftImg8bit.png` and `camera/SPLIT/CITY/*_camera.json`.

    The bottom quarter of every frame is pure red, standing in for the car's hood.
    """
    for number, ((city, seq), frames) in enumerate(snippets.items()):
        folder = root / "leftImg8bit_sequence" / split / city
        folder.mkdir(parents=True, exist_ok=True)
        base = texture(HEIGHT, WIDTH * 4, seed=number)
        for frame in frames:
            image = moving_frame(base, frame, HEIGHT, WIDTH).copy()
            image[HEIGHT * 3 // 4 :] = (255, 0, 0)
            Image.fromarray(image).save(folder / f"{city}_{seq:06d}_{frame:06d}_leftImg8bit.png")
    for city, seq in camera_for if camera_for is not None else snippets:
        folder = root / "camera" / split / city
        folder.mkdir(parents=True, exist_ok=True)
        data = {"extrinsic": {"baseline": 0.209313, "pitch": 0.038, "roll": 0.0, "x": 1.7, "y": 0.1, "yaw": -0.0195,
                              "z": 1.22}, "intrinsic": INTRINSIC}
        (folder / f"{city}_{seq:06d}_000019_camera.json").write_text(json.dumps(data))
    return root


@pytest.fixture
def cityscapes(tmp_path):
    snippets = {("aachen", 0): range(12), ("aachen", 1): range(8), ("bochum", 3): range(600, 610)}
    # bochum_000003 has no JSON of its own: it takes its city's.
    return make_cityscapes(tmp_path / "cs", snippets, camera_for=[("aachen", 0), ("bochum", 7)])


def test_every_second_frame_and_counts(cityscapes, tmp_path):
    out = tmp_path / "out"
    result = prepare_cityscapes(cityscapes, out, SETTINGS)
    refs = read_split(out, "train") + read_split(out, "val")
    by_folder = {f: sorted(r.frame_id for r in refs if r.folder == f) for f in {r.folder for r in refs}}
    # 12 frames -> 6 used -> 4 examples; 8 -> 4 -> 2; 10 -> 5 -> 3.
    assert by_folder == {
        "aachen_000000": ["000002", "000004", "000006", "000008"],
        "aachen_000001": ["000002", "000004"],
        "bochum_000003": ["000602", "000604", "000606"],
    }
    assert result.train + result.val == 9


def test_hood_is_cropped_and_intrinsics_follow(cityscapes, tmp_path):
    out = tmp_path / "out"
    prepare_cityscapes(cityscapes, out, SETTINGS)
    ref = ExampleRef("aachen_000000", "000004")
    for frame in read_example_image(out, ref, 3):
        red = (frame[..., 0] > 200) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
        assert red.mean() < 0.02  # no hood left
    # Crop keeps rows 0..23 (cx, cy unchanged), then resize 64x24 -> 32x12: sx = sy = 0.5.
    s = 0.5
    expected = [[INTRINSIC["fx"] * s, 0, (INTRINSIC["u0"] + 0.5) * s - 0.5],
                [0, INTRINSIC["fy"] * s, (INTRINSIC["v0"] + 0.5) * s - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(read_intrinsics(ref.cam_path(out)), expected, rtol=1e-12)


def test_a_gap_in_frame_numbers_splits_the_stream(tmp_path):
    root = make_cityscapes(tmp_path / "cs", {("ulm", 2): [0, 1, 2, 3, 4, 5, 20, 21, 22, 23, 24, 25]})
    out = tmp_path / "out"
    prepare_cityscapes(root, out, SETTINGS, every=1)
    folders = sorted({r.folder for r in read_split(out, "train") + read_split(out, "val")})
    assert folders == ["ulm_000002_000000", "ulm_000002_000020"]


def test_missing_camera_json_names_the_folder(tmp_path):
    root = make_cityscapes(tmp_path / "cs", {("jena", 1): range(6)}, camera_for=[])
    with pytest.raises(FileNotFoundError, match=r"camera/train/jena: no camera JSON for city 'jena'"):
        prepare_cityscapes(root, tmp_path / "out", SETTINGS)


def test_malformed_camera_json(tmp_path):
    path = tmp_path / "x_camera.json"
    path.write_text(json.dumps({"intrinsic": {"fx": 1.0}}))
    with pytest.raises(ValueError, match="x_camera.json: not a Cityscapes camera JSON"):
        read_camera_json(path)
    path.write_text("{broken")
    with pytest.raises(ValueError, match="x_camera.json: not a Cityscapes camera JSON"):
        read_camera_json(path)


def test_missing_split_folder(cityscapes, tmp_path):
    with pytest.raises(FileNotFoundError, match="leftImg8bit_sequence/val: split folder does not exist"):
        prepare_cityscapes(cityscapes, tmp_path / "out", SETTINGS, splits=("val",))


def test_cli_and_trainer_reads(cityscapes, tmp_path):
    out = tmp_path / "out"
    assert main(["prepare", "cityscapes", "--input", str(cityscapes), "--out", str(out),
                 "--height", "12", "--width", "32", "--workers", "1"]) == 0
    sample = ExampleDataset(DataConfig(roots=(str(out),), height=12, width=32), "val")[0]
    assert tuple(sample["images"].shape) == (3, 3, 12, 32)
