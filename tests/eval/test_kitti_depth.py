import numpy as np
import pytest

from kitti_eval_fixture import DATE, DRIVE, EXPECTED, HEIGHT, WIDTH, write_kitti_raw
from vid2depth.eval.depth import evaluate_depth_arrays, format_depth_table
from vid2depth.eval.kitti_depth import (
    KittiFrame,
    generate_depth_map,
    load_velodyne_points,
    parse_test_line,
    read_test_files,
    velodyne_depth_map,
)
from vid2depth.eval.evaluate import evaluate_kitti_depth


class TestVelodyneGroundTruth:
    def test_hand_made_calibration(self, tmp_path):
        write_kitti_raw(tmp_path)
        frame = KittiFrame(DATE, DRIVE, 2, "0000000069")
        depth = generate_depth_map(frame.calib_dir(tmp_path), frame.velodyne_path(tmp_path))
        assert depth.shape == (HEIGHT, WIDTH)  # from S_rect_02
        np.testing.assert_array_equal(depth, EXPECTED)

    def test_round_half_to_even_and_shift(self):
        P = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]])  # pixel = (x/z, y/z)
        points = np.array([[2.5, 1.5, 1.0, 1.0], [0.4, 0.4, 1.0, 1.0]])
        depth = velodyne_depth_map(points, P, 4, 4)
        # (2.5, 1.5) rounds to (2, 2), shifted to (1, 1); (0.4, 0.4) rounds to 0 -> -1: dropped
        assert depth[1, 1] == 2.5 and np.count_nonzero(depth) == 1

    def test_missing_velodyne_file(self, tmp_path):
        write_kitti_raw(tmp_path)
        with pytest.raises(FileNotFoundError, match="0000000070.bin"):
            generate_depth_map(tmp_path / DATE, tmp_path / DATE / DRIVE / "velodyne_points" / "data" / "0000000070.bin")

    def test_missing_calibration(self, tmp_path):
        write_kitti_raw(tmp_path)
        (tmp_path / DATE / "calib_velo_to_cam.txt").unlink()
        with pytest.raises(ValueError, match="calib_velo_to_cam.txt"):
            generate_depth_map(tmp_path / DATE, KittiFrame(DATE, DRIVE, 2, "0000000069").velodyne_path(tmp_path))

    def test_truncated_scan(self, tmp_path):
        path = tmp_path / "x.bin"
        np.zeros(5, np.float32).tofile(path)
        with pytest.raises(ValueError, match="x.bin"):
            load_velodyne_points(path)


class TestTestList:
    def test_shipped_eigen_list(self):
        frames = read_test_files()
        assert len(frames) == 697
        assert frames[0] == KittiFrame("2011_09_26", "2011_09_26_drive_0002_sync", 2, "0000000069")

    def test_monodepth_jpg_pairs(self):
        line = ("2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.jpg "
                "2011_09_26/2011_09_26_drive_0002_sync/image_03/data/0000000069.jpg")
        assert parse_test_line(line) == KittiFrame("2011_09_26", "2011_09_26_drive_0002_sync", 2, "0000000069")

    def test_monodepth2_layout(self):
        assert parse_test_line("2011_09_26/2011_09_26_drive_0002_sync 69 l") == KittiFrame(
            "2011_09_26", "2011_09_26_drive_0002_sync", 2, "0000000069"
        )
        assert parse_test_line("2011_09_26/2011_09_26_drive_0002_sync 69 r").camera == 3

    def test_bad_lines(self, tmp_path):
        with pytest.raises(ValueError, match="cannot parse"):
            parse_test_line("just/a/path.png")
        (tmp_path / "list.txt").write_text("\n")
        with pytest.raises(ValueError, match="empty"):
            read_test_files(tmp_path / "list.txt")
        with pytest.raises(FileNotFoundError):
            read_test_files(tmp_path / "nope.txt")


class TestEigenProtocol:
    def test_evaluate_from_files(self, tmp_path):
        lines = write_kitti_raw(tmp_path, frame_ids=("0000000001", "0000000002"))
        (tmp_path / "list.txt").write_text("\n".join(lines) + "\n")
        frames = read_test_files(tmp_path / "list.txt")
        # The Garg crop of a 6x8 frame keeps rows 2..4 and columns 0..6: pixels (2, 1) and (2, 0)
        # count, (1, 3) does not.
        preds = np.stack([EXPECTED * 3.0 + (EXPECTED == 0)] * 2)  # exact up to scale where gt is known
        results = evaluate_kitti_depth(tmp_path, frames, preds, progress=False)
        m80 = results["caps"]["80"]
        assert m80["count"] == 2 and m80["excluded"] == 0
        assert results["caps"]["50"]["count"] == 2
        assert m80["abs_rel"] == pytest.approx(0, abs=1e-6)
        assert m80["scale_median"] == pytest.approx(1 / 3)
        assert "| vid2depth | 80 m |" in format_depth_table(results)

    def test_prediction_count_mismatch(self, tmp_path):
        lines = write_kitti_raw(tmp_path)
        frames = [parse_test_line(line) for line in lines]
        with pytest.raises(ValueError, match="2 predictions for 1 frames"):
            evaluate_kitti_depth(tmp_path, frames, np.ones((2, 3, 4)), progress=False)

    def test_frame_without_valid_gt_is_excluded(self):
        gt_ok = np.full((10, 100), 10.0)
        gt_empty = np.zeros((10, 100))
        gt_empty[0, 0] = 10.0  # a point outside the Garg crop
        results = evaluate_depth_arrays([gt_ok, gt_empty], [np.full((5, 50), 2.0)] * 2, names=["a", "b"])
        for cap in ("80", "50"):
            assert results["caps"][cap]["count"] == 1
            assert results["caps"][cap]["excluded"] == 1
            assert results["excluded"][cap] == ["b"]
            assert not np.isnan(results["caps"][cap]["abs_rel"])

    def test_cap_50_excludes_far_points(self):
        gt = np.array([[10.0, 60.0]])
        pred = np.array([[10.0, 10.0]])
        r = evaluate_depth_arrays([gt], [pred], crop=None)
        assert r["caps"]["50"]["abs_rel"] == pytest.approx(0)
        assert r["caps"]["80"]["abs_rel"] > 0

    def test_prediction_resized_to_gt(self):
        gt = np.full((8, 12), 5.0)
        r = evaluate_depth_arrays([gt], [np.full((4, 6), 1.0)], crop=None)
        assert r["caps"]["80"]["abs_rel"] == pytest.approx(0)


def reference_style_depth_map(points, P, height, width):
    """The reference algorithm step by step (write all, then fix duplicates), as an oracle."""
    points = points[points[:, 0] >= 0]
    projected = (P @ points.T).T
    projected[:, :2] /= projected[:, 2:3]
    projected[:, 2] = points[:, 0]
    u = np.round(projected[:, 0]) - 1
    v = np.round(projected[:, 1]) - 1
    keep = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, z = u[keep].astype(int), v[keep].astype(int), projected[keep, 2]
    depth = np.zeros((height, width))
    depth[v, u] = z
    seen = {}
    for i, key in enumerate(zip(v, u)):
        seen.setdefault(key, []).append(i)
    for (row, col), members in seen.items():
        if len(members) > 1:
            depth[row, col] = z[members].min()
    return depth


def test_matches_reference_algorithm_on_realistic_calibration():
    rng = np.random.default_rng(1)
    # KITTI 2011_09_26 rectified camera 2 and a velodyne-to-camera rotation
    P_rect = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    T[:3, 3] = [-0.004, -0.076, -0.27]
    P = P_rect @ T
    xyz = np.stack([rng.uniform(-10, 60, 20000), rng.uniform(-20, 20, 20000), rng.uniform(-2, 2, 20000)], 1)
    xyz[:2000] = np.round(xyz[:2000])  # many exact repeats: duplicate pixels
    points = np.concatenate([xyz, np.ones((len(xyz), 1))], 1)
    ours = velodyne_depth_map(points, P, 375, 1242)
    oracle = reference_style_depth_map(points, P, 375, 1242)
    assert np.count_nonzero(oracle) > 1000
    np.testing.assert_allclose(ours, oracle.astype(np.float32))


def test_ground_truth_is_read_lazily(tmp_path):
    from vid2depth.eval.kitti_depth import VelodyneGroundTruth

    lines = write_kitti_raw(tmp_path, frame_ids=("0000000001", "0000000002"))
    frames = [parse_test_line(line) for line in lines]
    frames[1].velodyne_path(tmp_path).unlink()
    gts = VelodyneGroundTruth(tmp_path, frames)
    assert len(gts) == 2
    np.testing.assert_array_equal(gts[0], EXPECTED)
    with pytest.raises(FileNotFoundError, match="0000000002.bin"):
        gts[1]
    with pytest.raises(FileNotFoundError, match="nowhere"):
        VelodyneGroundTruth(tmp_path / "nowhere", frames)
