import numpy as np
import pytest
from PIL import Image

from vid2depth.eval.visualize import colorize_depth, disparity_vmax, plot_trajectory, read_ply, write_ply


def test_colorize_near_is_bright_and_invalid_black():
    depth = np.array([[1.0, 2.0, 100.0, 0.0]])
    rgb = colorize_depth(depth)
    assert rgb.shape == (1, 4, 3) and rgb.dtype == np.uint8
    brightness = rgb.astype(int).sum(-1)[0]
    assert brightness[0] > brightness[1] > brightness[2]
    assert brightness[3] == 0
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        colorize_depth(np.ones((2, 2, 1)))


def test_ply_round_trip_and_header(tmp_path):
    points = np.array([[0, 0, 1], [1.5, -2, 3]], dtype=np.float32)
    colors = np.array([[255, 0, 0], [0, 10, 20]], dtype=np.uint8)
    write_ply(tmp_path / "c.ply", points, colors)
    data = (tmp_path / "c.ply").read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 2\n")
    assert len(data) - data.index(b"end_header\n") - len(b"end_header\n") == 2 * 15
    back, back_colors = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(back, points)
    np.testing.assert_array_equal(back_colors, colors)
    write_ply(tmp_path / "p.ply", points)
    assert read_ply(tmp_path / "p.ply")[1] is None
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "x.ply", points, colors[:1])


def test_plot_trajectory(tmp_path):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 2, 3] = np.arange(5)
    plot_trajectory(tmp_path / "t.png", [poses, poses * 1.1], ["truth", "prediction"])
    assert Image.open(tmp_path / "t.png").size[0] > 100
    with pytest.raises(ValueError, match="labels"):
        plot_trajectory(tmp_path / "t.png", [poses], ["a", "b"])


def test_shared_colour_scale():
    near, far = np.full((2, 2), 1.0), np.full((2, 2), 4.0)
    vmax = disparity_vmax(np.stack([near, far]))
    assert vmax == pytest.approx(1.0)
    assert colorize_depth(far, vmax=vmax).astype(int).sum() < colorize_depth(near, vmax=vmax).astype(int).sum()
    assert disparity_vmax(np.zeros((3, 3))) == 1.0
