import torch

from vid2depth.geometry.camera import backproject, invert_intrinsics, make_intrinsics
from vid2depth.geometry.normals import estimate_normals


def _plane_cloud(batch=1, tilt=0.0, h=6, w=8):
    K = make_intrinsics(5.0, 5.0, 3.5, 2.5, dtype=torch.float64).expand(batch, 3, 3)
    # Plane z = 3 + tilt * x in camera coordinates: depth along each ray solves z = 3 + tilt * x.
    rays = backproject(torch.ones(batch, 1, h, w, dtype=torch.float64), invert_intrinsics(K))
    depth = 3.0 / (1 - tilt * rays[..., 0])
    return backproject(depth.unsqueeze(1), invert_intrinsics(K))


def test_fronto_parallel_plane_faces_camera():
    normals, valid = estimate_normals(_plane_cloud(batch=3))
    assert valid[:, 1:-1, 1:-1].all() and not valid[:, 0].any() and not valid[:, :, -1].any()
    interior = normals[:, 1:-1, 1:-1]
    torch.testing.assert_close(interior, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand_as(interior))


def test_tilted_plane_normal():
    normals, valid = estimate_normals(_plane_cloud(tilt=0.5))
    expected = torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64)
    expected = expected / expected.norm()
    torch.testing.assert_close(normals[0, 2, 3], expected)


def test_invalid_and_degenerate_points():
    points = _plane_cloud()
    points[0, 2, 3, 2] = 0.0  # invalid depth: it and its four neighbours lose their normal
    normals, valid = estimate_normals(points)
    assert not valid[0, 2, 3] and not valid[0, 2, 2] and not valid[0, 1, 3]
    assert valid[0, 4, 6]
    same = torch.ones(1, 5, 5, 3)
    n, v = estimate_normals(same)
    assert not v.any() and torch.isfinite(n).all() and (n == 0).all()
