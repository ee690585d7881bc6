import json

import av
import numpy as np
import pytest
from kitti_fixtures import moving_frame, texture
from PIL import Image

from vid2depth.cli import main
from vid2depth.config import DataConfig
from vid2depth.data.dataset import ExampleDataset
from vid2depth.data.format import ExampleRef, read_intrinsics, read_split
from vid2depth.data.prepare import PrepareSettings, intrinsics_from_hfov_np
from vid2depth.data.video import VideoFrames, camera_spec, prepare_video

HEIGHT, WIDTH = 64, 96
SETTINGS = PrepareSettings(height=16, width=32, workers=1)
HFOV = camera_spec(hfov_deg=60.0)


def frames(count, seed=0):
    base = texture(HEIGHT, WIDTH * 6, seed=seed)
    return [moving_frame(base, i, HEIGHT, WIDTH, step=4) for i in range(count)]


def write_video(path, images, fps=30):
    """Encode RGB frames with H.264 at high quality (so static frames stay near-identical)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = images[0].shape[1], images[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12"}
        for image in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def refs(out):
    return sorted(read_split(out, "train") + read_split(out, "val"), key=lambda r: (r.folder, r.frame_id))


@pytest.fixture
def clip(tmp_path):
    return write_video(tmp_path / "walk.mp4", frames(12))


def test_every_n_and_hfov_intrinsics(clip, tmp_path):
    out = tmp_path / "out"
    result = prepare_video(clip, out, SETTINGS, HFOV, every=2, static_threshold=0)
    assert [r.frame_id for r in refs(out)] == ["0000000002", "0000000004", "0000000006", "0000000008"]
    assert {r.folder for r in refs(out)} == {"walk"}
    assert result.manifest["counts"]["frames_decoded"] == 12
    assert VideoFrames(clip, every=2).estimated_frames == 6 and VideoFrames(clip, fps=10.0).estimated_frames == 4
    f = (WIDTH / 2) / np.tan(np.radians(30.0))
    sx, sy = 32 / WIDTH, 16 / HEIGHT
    expected = [[f * sx, 0, (WIDTH / 2) * sx - 0.5], [0, f * sy, (HEIGHT / 2) * sy - 0.5], [0, 0, 1]]
    np.testing.assert_allclose(read_intrinsics(ExampleRef("walk", "0000000004").cam_path(out)), expected, rtol=1e-12)
    np.testing.assert_allclose(intrinsics_from_hfov_np(WIDTH, HEIGHT, 60.0)[0, 0], f)


def test_fps_sampling_by_timestamp(clip, tmp_path):
    out = tmp_path / "out"
    prepare_video(clip, out, SETTINGS, HFOV, fps=10.0, static_threshold=0)
    # 30 fps sampled at 10 fps: frames 0, 3, 6, 9.
    assert [r.frame_id for r in refs(out)] == ["0000000003", "0000000006"]


def test_three_crops(clip, tmp_path):
    out = tmp_path / "out"
    prepare_video(clip, out, SETTINGS, HFOV, every=3, crops="three", static_threshold=0)
    assert sorted({r.folder for r in refs(out)}) == ["walk_lower", "walk_middle", "walk_upper"]
    crop = round(WIDTH * 16 / 32)  # 48 rows of the 16:32 aspect; tops 0, 8, 16
    f = (WIDTH / 2) / np.tan(np.radians(30.0))
    s = 32 / WIDTH
    assert crop == 48 and s == 16 / crop
    for folder, top in (("walk_upper", 0), ("walk_middle", 8), ("walk_lower", 16)):
        K = read_intrinsics(ExampleRef(folder, "0000000003").cam_path(out))
        cy = (HEIGHT - 1) / 2 - top
        np.testing.assert_allclose(K, [[f * s, 0, (WIDTH / 2) * s - 0.5], [0, f * s, (cy + 0.5) * s - 0.5], [0, 0, 1]])


def test_static_frames_are_removed(tmp_path):
    moving = frames(4)
    held = [moving[0]] * 4 + [moving[1], moving[2], moving[3]]  # the camera waits, then moves
    clip = write_video(tmp_path / "wait.mp4", held)
    out = tmp_path / "out"
    result = prepare_video(clip, out, SETTINGS, HFOV)
    assert result.manifest["counts"]["static_frames_removed_by_difference"] == 3
    assert [r.frame_id for r in refs(out)] == ["0000000004", "0000000005"]


def test_cam_file_and_explicit_intrinsics(clip, tmp_path):
    cam = tmp_path / "cam.txt"
    cam.write_text("80,0,47.5,0,80,31.5,0,0,1\n")
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    prepare_video(clip, out_a, SETTINGS, camera_spec(cam_file=cam), static_threshold=0)
    prepare_video(clip, out_b, SETTINGS, camera_spec(intrinsics=(80.0, 80.0, 47.5, 31.5)), static_threshold=0)
    ref = ExampleRef("walk", "0000000001")
    np.testing.assert_allclose(read_intrinsics(ref.cam_path(out_a)), read_intrinsics(ref.cam_path(out_b)))
    assert read_intrinsics(ref.cam_path(out_a))[0, 0] == pytest.approx(80 * 32 / WIDTH)


@pytest.mark.parametrize(
    "intrinsics, match",
    [((80.0, 80.0, 500.0, 31.5), r"principal point \(500.0, 31.5\) lies outside the 96x64 image"),
     ((-1.0, 80.0, 47.5, 31.5), "focal lengths must be > 0")],
)
def test_impossible_intrinsics(clip, tmp_path, intrinsics, match):
    with pytest.raises(ValueError, match=match):
        prepare_video(clip, tmp_path / "out", SETTINGS, camera_spec(intrinsics=intrinsics))


def test_unreadable_zero_frame_and_short_videos_are_clear_errors(tmp_path):
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"not a video" * 50)
    with pytest.raises(ValueError, match=r"garbage.mp4: cannot open video"):
        prepare_video(garbage, tmp_path / "o1", SETTINGS, HFOV)
    empty = tmp_path / "empty.mkv"
    with av.open(str(empty), "w") as container:
        stream = container.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        container.start_encoding()
    with pytest.raises(ValueError, match=r"empty.mkv: cannot open video"):
        prepare_video(empty, tmp_path / "o2", SETTINGS, HFOV)
    short = write_video(tmp_path / "short.mp4", frames(2))
    with pytest.raises(ValueError, match=r"short.mp4: only 2 frame\(s\) kept of 2 read: fewer than one 3-frame example"):
        prepare_video(short, tmp_path / "o3", SETTINGS, HFOV, static_threshold=0)
    assert not (tmp_path / "o3" / "train.txt").exists()


def test_truncated_video_keeps_what_decodes(tmp_path):
    full = write_video(tmp_path / "full.mkv", frames(30))
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 3 // 4])
    out = tmp_path / "out"
    result = prepare_video(cut, out, SETTINGS, HFOV, static_threshold=0)
    assert 0 < result.manifest["counts"]["frames_decoded"] < 30
    assert len(refs(out)) == result.manifest["counts"]["frames_decoded"] - 2


def test_folder_of_videos_skips_a_bad_one(clip, tmp_path):
    folder = tmp_path / "videos"
    folder.mkdir()
    clip.rename(folder / "a.mp4")
    write_video(folder / "b.mov", frames(5, seed=1))
    (folder / "c.mkv").write_bytes(b"\0" * 100)
    out = tmp_path / "out"
    prepare_video(folder, out, SETTINGS, HFOV, static_threshold=0)
    assert sorted({r.folder for r in refs(out)}) == ["a", "b"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert [s["input"] for s in manifest["skipped"]] == [str(folder / "c.mkv")]
    assert "cannot open video" in manifest["skipped"][0]["reason"]


def _save_with_focal_35mm(image, path, f35):
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = f35
    Image.fromarray(image).save(path, exif=exif, quality=95)


def test_image_folder_with_exif_focal_length(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for i, image in enumerate(frames(4)):
        _save_with_focal_35mm(image, folder / f"img_{i:03d}.jpg", 28)
    out = tmp_path / "out"
    prepare_video(folder, out, SETTINGS, camera_spec(allow_exif=True), static_threshold=0)
    assert [r.frame_id for r in refs(out)] == ["img_001", "img_002"]
    f = 28 * np.hypot(WIDTH, HEIGHT) / np.hypot(36, 24)
    K = read_intrinsics(ExampleRef("shots", "img_001").cam_path(out))
    np.testing.assert_allclose(K[0, 0], f * 32 / WIDTH)
    np.testing.assert_allclose(K[1, 1], f * 16 / HEIGHT)


def test_image_folder_errors(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for i, image in enumerate(frames(3)):
        Image.fromarray(image).save(folder / f"{i}.png")
    with pytest.raises(ValueError, match=r"0.png: no EXIF FocalLengthIn35mmFilm entry"):
        prepare_video(folder, tmp_path / "o", SETTINGS, camera_spec(allow_exif=True))
    with pytest.raises(ValueError, match="--fps needs timestamps"):
        prepare_video(folder, tmp_path / "o", SETTINGS, HFOV, fps=5.0)
    with pytest.raises(ValueError, match="videos carry no focal length"):
        camera_spec()


def test_cli_end_to_end_and_rerun(clip, tmp_path, capsys):
    out = tmp_path / "out"
    args = ["prepare", "video", "--input", str(clip), "--out", str(out), "--hfov", "50.9",
            "--height", "16", "--width", "32", "--workers", "1"]
    assert main(args) == 0
    assert "10 examples (9 train, 1 val; 10 written" in capsys.readouterr().out
    assert main(args) == 0
    assert "0 written, 10 already complete" in capsys.readouterr().out
    sample = ExampleDataset(DataConfig(roots=(str(out),), height=16, width=32), "train")[0]
    assert tuple(sample["images"].shape) == (3, 3, 16, 32)


def test_cli_video_without_intrinsics_is_one_line(clip, tmp_path, capsys):
    assert main(["prepare", "video", "--input", str(clip), "--out", str(tmp_path / "o"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "give --hfov DEG, --cam FILE or --intrinsics" in err[0]


def test_unknown_intrinsics_nominal_camera_and_train_needs_learning(clip, tmp_path, capsys):
    out, run = tmp_path / "out", tmp_path / "run"
    args = ["prepare", "video", "--input", str(clip), "--out", str(out), "--unknown-intrinsics",
            "--height", "16", "--width", "32", "--workers", "1"]
    assert main(args) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["intrinsics_known"] is False and manifest["settings"]["intrinsics"].startswith("unknown")
    # The nominal camera: 60 degrees of the original frame, resized by the pixel-centre rule.
    expected = intrinsics_from_hfov_np(WIDTH, HEIGHT, 60.0)
    sx, sy = 32 / WIDTH, 16 / HEIGHT
    expected[0, 0] *= sx
    expected[1, 1] *= sy
    expected[0, 2], expected[1, 2] = (expected[0, 2] + 0.5) * sx - 0.5, (expected[1, 2] + 0.5) * sy - 0.5
    np.testing.assert_allclose(read_intrinsics(refs(out)[0].cam_path(out)), expected, rtol=1e-12)
    capsys.readouterr()

    tiny = ["--width-mult", "0.125", "--num-workers", "0", "--batch-size", "2", "--max-steps", "1",
            "--icp-weight", "0", "--device", "cpu", "--set", "loss.num_scales=3"]
    assert main(["train", "--data", str(out), "--out", str(run), *tiny]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "intrinsics are unknown" in err[0] and "--learn-intrinsics" in err[0]
    assert not run.exists()
    assert main(["train", "--data", str(out), "--out", str(run), *tiny, "--learn-intrinsics"]) == 0
    assert (run / "checkpoints" / "last.pt").is_file()


def test_unknown_intrinsics_excludes_the_other_camera_options(clip, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["prepare", "video", "--input", str(clip), "--out", str(tmp_path / "o"), "--unknown-intrinsics",
              "--hfov", "50"])
    assert "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(ValueError, match="only one of"):
        camera_spec(hfov_deg=50.0, unknown=True)
