import json

import numpy as np
import pytest
import torch
from PIL import Image

from vid2depth.data.format import ExampleRef, read_example_image, read_intrinsics
from vid2depth.data.prepare import (
    CameraSpec,
    FileFrames,
    PrepareSettings,
    Stream,
    View,
    check_intrinsics,
    crop_intrinsics_np,
    fit_frame,
    fit_intrinsics,
    fit_sparse_depth,
    intrinsics_from_hfov_np,
    make_K,
    make_views,
    mean_abs_difference,
    package_list,
    prepare_streams,
    run_stream,
    scale_intrinsics_np,
    split_refs,
)
from vid2depth.geometry.camera import intrinsics_from_hfov, scale_intrinsics

SMALL = PrepareSettings(height=8, width=16, workers=1)


class TestIntrinsics:
    def test_scale_hand_computed(self):
        K = scale_intrinsics_np(make_K(100.0, 80.0, 50.0, 40.0), 0.5, 0.25)
        np.testing.assert_allclose(K, [[50.0, 0, 0.5 * 50.5 - 0.5], [0, 20.0, 0.25 * 40.5 - 0.5], [0, 0, 1]])

    def test_scale_matches_geometry_core(self):
        K = make_K(721.5, 721.5, 609.6, 172.9)
        ours = scale_intrinsics_np(K, 416 / 1242, 128 / 375)
        theirs = scale_intrinsics(torch.from_numpy(K), 416 / 1242, 128 / 375).numpy()
        np.testing.assert_allclose(ours, theirs, rtol=1e-12)

    def test_scale_round_trip_and_crop(self):
        K = make_K(100.0, 80.0, 50.0, 40.0)
        np.testing.assert_allclose(scale_intrinsics_np(scale_intrinsics_np(K, 0.3, 0.7), 1 / 0.3, 1 / 0.7), K)
        np.testing.assert_allclose(crop_intrinsics_np(K, 10, 5)[:2, 2], [40.0, 35.0])

    def test_hfov(self):
        K = intrinsics_from_hfov_np(100, 60, 90.0)
        np.testing.assert_allclose(K, [[50.0, 0, 49.5], [0, 50.0, 29.5], [0, 0, 1]], atol=1e-12)
        np.testing.assert_allclose(K, intrinsics_from_hfov(100, 60, 90.0).double().numpy(), rtol=1e-6)
        with pytest.raises(ValueError, match=r"field of view must be in \(0, 180\)"):
            intrinsics_from_hfov_np(100, 60, 180.0)

    @pytest.mark.parametrize(
        "K, match",
        [
            (make_K(0.0, 10.0, 5.0, 5.0), "focal lengths must be > 0"),
            (make_K(10.0, 10.0, 50.0, 5.0), r"principal point \(50.0, 5.0\) lies outside the 20x10 image"),
            (make_K(np.nan, 10.0, 5.0, 5.0), "intrinsics contain a non-finite value"),
            (np.eye(2), r"intrinsics must be 3x3, got shape \(2, 2\)"),
        ],
    )
    def test_impossible_intrinsics(self, K, match):
        with pytest.raises(ValueError, match=f"cam.txt: {match}"):
            check_intrinsics(K, 10, 20, "cam.txt")


class TestViews:
    def test_three_crops_of_a_720p_frame(self):
        views = make_views(720, 1280, 128, 416, crops="three")
        crop = round(1280 * 128 / 416)  # 394 rows keep the 128:416 aspect
        assert [(v.suffix, v.top, v.height, v.width) for v in views] == [
            ("_upper", 0, crop, 1280), ("_middle", (720 - crop) // 2, crop, 1280), ("_lower", 720 - crop, crop, 1280)]

    def test_frames_not_taller_than_the_output_aspect_stay_whole(self):
        assert make_views(375, 1242, 128, 416, crops="three") == [View("", 0, 0, 375, 1242)]

    def test_hood_crop(self):
        assert make_views(1024, 2048, 128, 416, crop_bottom=0.25) == [View("", 0, 0, 768, 2048)]

    def test_fitted_pixels_follow_the_exact_pixel_centre_rule(self):
        # A horizontal ramp: after resizing, pixel u' must hold the value at u = (u' + 0.5) / s - 0.5,
        # the same map that fit_intrinsics applies to cx (interior pixels; borders clamp).
        ramp = np.tile(np.arange(200, dtype=np.uint8)[None, :, None], (40, 1, 3))
        view = View("", 0, 0, 40, 200)
        out = fit_frame(ramp, view, 10, 50)
        s = 50 / 200
        expected = (np.arange(50) + 0.5) / s - 0.5
        np.testing.assert_allclose(out[5, 2:-2, 0], expected[2:-2], atol=1.0)
        K = fit_intrinsics(make_K(100.0, 100.0, 99.5, 19.5), view, 10, 50)
        assert K[0, 2] == pytest.approx((99.5 + 0.5) * s - 0.5)

    @pytest.mark.parametrize("out_height, out_width", [(128, 416), (100, 333)])
    def test_large_shrinks_keep_the_pixel_centre_rule(self, out_height, out_width):
        # 720x1280 -> 128x416 box-reduces by (5, 3) before the bilinear pass; the ramps must still
        # land where the exact rule puts them, in both axes (values scaled into 0..255).
        u = np.tile(np.linspace(0, 255, 1280)[None, :], (720, 1))
        v = np.tile(np.linspace(0, 255, 720)[:, None], (1, 1280))
        image = np.stack([u, v, np.zeros_like(u)], -1).round().astype(np.uint8)
        out = fit_frame(image, View("", 0, 0, 720, 1280), out_height, out_width).astype(float)
        u_in = (np.arange(out_width) + 0.5) * 1280 / out_width - 0.5
        v_in = (np.arange(out_height) + 0.5) * 720 / out_height - 0.5
        np.testing.assert_allclose(out[out_height // 2, 3:-3, 0], (u_in * 255 / 1279)[3:-3], atol=1.5)
        np.testing.assert_allclose(out[3:-3, out_width // 2, 1], (v_in * 255 / 719)[3:-3], atol=1.5)

    def test_sparse_depth_hand_computed(self):
        # 6x8 -> 3x4 (s = 0.5): input pixel (v, u) lands in output pixel (v // 2, u // 2).
        depth = np.zeros((6, 8), np.float32)
        depth[0, 0] = 7.0
        depth[1, 1] = 5.0  # same output pixel (0, 0): the nearer point wins
        depth[5, 7] = 9.0  # -> (2, 3)
        depth[2, 5] = 3.0  # -> (1, 2)
        out = fit_sparse_depth(depth, View("", 0, 0, 6, 8), 3, 4)
        expected = np.zeros((3, 4), np.float32)
        expected[0, 0], expected[2, 3], expected[1, 2] = 5.0, 9.0, 3.0
        np.testing.assert_array_equal(out, expected)
        # Crop rows 2..5 and resize 4x8 -> 4x2 (sx = 0.25): u = 5 -> floor(5.5 / 4) = 1.
        cropped = fit_sparse_depth(depth, View("_lower", 2, 0, 4, 8), 4, 2)
        assert cropped[0, 1] == 3.0 and cropped[3, 1] == 9.0 and np.count_nonzero(cropped) == 2

    def test_sparse_depth_lines_up_with_the_fitted_intrinsics(self):
        # A point projected with the full-size K lands where the fitted K projects it (to within
        # the half output pixel of rounding at each size).
        K = make_K(70.0, 70.0, 39.5, 11.5)
        view, (out_h, out_w) = View("", 0, 0, 24, 80), (16, 40)
        K_out = fit_intrinsics(K, view, out_h, out_w)
        point = np.array([1.3, -0.4, 6.0])
        u, v = (K @ point)[:2] / point[2]
        depth = np.zeros((24, 80), np.float32)
        depth[int(round(v)), int(round(u))] = 6.0
        (v_out,), (u_out,) = np.nonzero(fit_sparse_depth(depth, view, out_h, out_w))
        u_fit, v_fit = (K_out @ point)[:2] / point[2]
        assert abs(u_out - u_fit) <= 0.5 + 0.5 * out_w / 80 and abs(v_out - v_fit) <= 0.5 + 0.5 * out_h / 24

    def test_crop_then_resize_intrinsics(self):
        view = View("_middle", top=10, left=0, height=40, width=80)
        K = fit_intrinsics(make_K(60.0, 50.0, 39.5, 30.0), view, 20, 40)
        np.testing.assert_allclose(K, [[30.0, 0, 0.5 * 40.0 - 0.5], [0, 25.0, 0.5 * (20.0 + 0.5) - 0.5], [0, 0, 1]])


def test_mean_abs_difference():
    a = np.zeros((2, 2, 3), np.uint8)
    assert mean_abs_difference(a, a) == 0
    assert mean_abs_difference(a, np.full_like(a, 255)) == 1.0
    assert mean_abs_difference(np.full_like(a, 10), np.zeros_like(a)) == pytest.approx(10 / 255)


def test_split_is_seeded_disjoint_and_keeps_one_val():
    refs = [ExampleRef("a", f"{i:04d}") for i in range(25)]
    train, val = split_refs(refs, 0.1, seed=3)
    assert len(val) == 2 and len(train) == 23 and not set(train) & set(val)
    assert split_refs(list(reversed(refs)), 0.1, seed=3) == (train, val)
    assert split_refs(refs, 0.1, seed=4) != (train, val)
    assert len(split_refs(refs[:3], 0.1, 0)[1]) == 1
    assert split_refs(refs[:3], 0.0, 0)[1] == []


def test_package_lists_have_the_published_sizes():
    assert len(package_list("kitti_test_scenes_eigen.txt")) == 28
    assert len(package_list("kitti_test_files_eigen.txt")) == 697
    assert len(package_list("kitti_static_frames.txt")) == 8044


def _texture(seed=0, height=12, width=80):
    rng = np.random.default_rng(seed)
    return np.asarray(Image.fromarray(rng.integers(0, 256, (height // 2, width // 2, 3), dtype=np.uint8)).resize((width, height)))


def _image_files(folder, frames, corrupt=()):
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, frame in enumerate(frames):
        path = folder / f"{i:04d}.png"
        Image.fromarray(frame).save(path)
        if i in corrupt:
            path.write_bytes(path.read_bytes()[:40])  # a truncated PNG
        paths.append(path)
    return paths


def _stream(paths, static_threshold=0.0, folder="cam"):
    camera = CameraSpec.fixed(make_K(20.0, 20.0, 11.5, 5.5), "test K")
    return Stream(folder, str(paths[0].parent), FileFrames(paths, [p.stem for p in paths]), camera,
                  static_threshold=static_threshold)


def _moving(n):
    base = _texture(width=200)
    return [np.ascontiguousarray(base[:, 3 * i : 3 * i + 24]) for i in range(n)]


def test_examples_never_span_an_unreadable_frame(tmp_path):
    paths = _image_files(tmp_path / "in", _moving(7), corrupt={3})
    report = run_stream(_stream(paths), tmp_path / "out", SMALL)
    # Frames 0-2 and 4-6 are two separate runs: one example each, none across frame 3.
    assert [r.frame_id for r in report.refs] == ["0001", "0005"]
    assert report.skipped == [{"input": str(paths[3]), "reason": report.skipped[0]["reason"]}]
    assert str(paths[3]) in report.skipped[0]["reason"] and "cannot read image" in report.skipped[0]["reason"]


def test_example_content_and_intrinsics(tmp_path):
    # Smooth frames, so that JPEG's loss stays small next to the content.
    u, v = np.meshgrid(np.arange(24), np.arange(12))
    frames = [np.stack([u * 10, v * 20, np.full_like(u, 60 * i)], -1).astype(np.uint8) for i in range(3)]
    paths = _image_files(tmp_path / "in", frames)
    run_stream(_stream(paths), tmp_path / "out", PrepareSettings(height=6, width=12, workers=1))
    ref = ExampleRef("cam", "0001")
    written = read_example_image(tmp_path / "out", ref, 3)
    for i, (got, frame) in enumerate(zip(written, frames)):
        want = np.asarray(Image.fromarray(frame).resize((12, 6), Image.Resampling.BILINEAR)).astype(float)
        # JPEG's chroma subsampling blurs across the frame seams of such tiny strips.
        assert np.abs(got.astype(float) - want).mean() < 12
        assert got[..., 2].mean() == pytest.approx(60 * i, abs=8)  # frames in order
    K = read_intrinsics(ref.cam_path(tmp_path / "out"))
    np.testing.assert_allclose(K, [[10.0, 0, 0.5 * 12.0 - 0.5], [0, 10.0, 0.5 * 6.0 - 0.5], [0, 0, 1]])


def test_static_frames_are_dropped_by_difference(tmp_path):
    moving = _moving(4)
    frames = [moving[0], moving[0], moving[0], moving[1], moving[2], moving[3]]
    paths = _image_files(tmp_path / "in", frames)
    report = run_stream(_stream(paths, static_threshold=0.01), tmp_path / "out", SMALL)
    assert report.static_removed == 2 and report.frames_kept == 4
    assert [r.frame_id for r in report.refs] == ["0003", "0004"]
    assert len(run_stream(_stream(paths), tmp_path / "out2", SMALL).refs) == 4


def test_no_example_is_an_error_naming_the_input(tmp_path):
    paths = _image_files(tmp_path / "in", _moving(2))
    with pytest.raises(ValueError, match=r"no 3-frame example could be made .*only 2 frame\(s\) kept of 2 read"):
        prepare_streams([_stream(paths)], tmp_path / "out", SMALL, "test", tmp_path / "in")


def test_bad_intrinsics_stop_with_the_source_named(tmp_path):
    paths = _image_files(tmp_path / "in", _moving(3))
    stream = _stream(paths)
    stream.camera = CameraSpec.fixed(make_K(20.0, 20.0, 500.0, 5.5), "my_cam.txt")
    with pytest.raises(ValueError, match=r"my_cam.txt: principal point \(500.0, 5.5\) lies outside the 24x12 image"):
        prepare_streams([stream], tmp_path / "out", SMALL, "test", tmp_path / "in")


def test_rerun_skips_complete_examples_and_rewrites_half_written_ones(tmp_path):
    paths = _image_files(tmp_path / "in", _moving(6))
    out = tmp_path / "out"
    first = prepare_streams([_stream(paths)], out, SMALL, "test", tmp_path / "in")
    assert (first.written, first.existing, first.train + first.val) == (4, 0, 4)
    texts = {name: (out / name).read_text() for name in ("train.txt", "val.txt")}
    # An interrupted writer leaves the intrinsics but not the image (written last): not complete.
    (out / "cam" / "0002.jpg").unlink()
    image = out / "cam" / "0003.jpg"
    stamp = image.stat().st_mtime_ns
    second = prepare_streams([_stream(paths)], out, SMALL, "test", tmp_path / "in")
    assert (second.written, second.existing) == (1, 3)
    assert image.stat().st_mtime_ns == stamp
    assert {name: (out / name).read_text() for name in texts} == texts
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"]["examples_already_complete"] == 3
    assert manifest["settings"]["height"] == 8


def test_settings_validation():
    with pytest.raises(ValueError, match="seq_length must be >= 2"):
        PrepareSettings(seq_length=1)
    with pytest.raises(ValueError, match=r"val_fraction must be in \[0, 1\)"):
        PrepareSettings(val_fraction=1.0)
