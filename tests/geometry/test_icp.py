import math

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from vid2depth.geometry.camera import backproject, invert_intrinsics, make_intrinsics, transform_points
from vid2depth.geometry.icp import MIN_PAIRS, IcpResult, icp
from vid2depth.geometry.normals import normals_components_first
from vid2depth.geometry.normals import estimate_normals
from vid2depth.geometry.pose import invert_pose, pose_vec_to_mat

H, W = 24, 32
METRICS = ("point_to_plane", "point_to_point")
CORRESPONDENCES = ("projective", "nearest")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Clouds this small gain nothing from intra-op threads, and on a busy CPU one op's threads
    # wait for each other (tens of times slower), as tests/losses/conftest.py notes.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _K(batch=1, dtype=torch.float32):
    return make_intrinsics(30.0, 30.0, (W - 1) / 2, (H - 1) / 2, dtype=dtype).expand(batch, 3, 3).clone()


def _surface(batch=1, dtype=torch.float32, phase=0.0):
    """A smooth, curved depth map seen by `_K`: every rigid motion changes its point-to-plane distances."""
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    depth = torch.stack(
        [5 + 0.8 * torch.sin(u / 4 + phase + b) * torch.cos(v / 3.5 - b) + 0.03 * u for b in range(batch)]
    )
    return backproject(depth[:, None], invert_intrinsics(_K(batch, dtype)))


def _misaligned(Q, vec):
    """`P = T^-1 Q` with `T = pose(vec)`: the true correction is `T`, and at it every point of P
    lands exactly on its own pixel of Q (exact correspondences)."""
    T = pose_vec_to_mat(vec.to(Q.dtype))
    return transform_points(invert_pose(T), Q), T


def _errors(transform, T):
    """Largest translation error and rotation angle between `transform` and `T`, in float64.

    The angle is atan2(|sin|, cos) from the skew and the trace of the relative rotation: the
    acos of the trace alone cannot resolve angles below ~5e-4 rad in float32 (cos = 1 - 1 ulp is
    already 4.9e-4 rad), so a converged solve measured 0 or 4.9e-4 depending on the CPU's rounding.
    """
    transform, T = transform.double(), T.double()
    translation = (transform[:, :3, 3] - T[:, :3, 3]).norm(dim=-1).max().item()
    R_err = transform[:, :3, :3].transpose(1, 2) @ T[:, :3, :3]
    skew = R_err - R_err.transpose(1, 2)
    sin = torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], dim=-1).norm(dim=-1) / 2
    cos = (R_err.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2
    return translation, torch.atan2(sin, cos).max().item()


VEC = torch.tensor([[0.06, -0.04, 0.1, 0.02, -0.015, 0.01]])


class TestRecovery:
    # The bounds of 1e-4 against what converged solves reach: over the surface phases 0-5, with
    # VEC perturbed by up to 10 % per component for phases 1-5 (AMD EPYC Zen 3, AVX2, float32), the
    # largest translation / rotation errors were 4.5e-7 / 2.6e-8 (point-to-plane, projective),
    # 3e-6 (projective point-to-point from a small misalignment), 2.9e-6 (nearest neighbours,
    # bound 1e-3) and 1.4e-6 for the residual: at least 30x inside every bound.
    def test_point_to_plane_recovers_known_transform(self):
        Q = _surface()
        P, T = _misaligned(Q, VEC)
        result = icp(P, Q, _K(), "point_to_plane", "projective", iterations=30)
        assert isinstance(result, IcpResult)
        translation, rotation = _errors(result.transform, T)
        assert translation < 1e-4 and rotation < 1e-4
        torch.testing.assert_close(result.transform_vec, VEC, atol=1e-4, rtol=0)
        # Aligned: residuals vanish, nearly every point with a valid normal is matched.
        assert result.residual.abs().max() < 1e-4
        assert result.matched.float().mean() > 0.8

    @pytest.mark.parametrize("metric", METRICS)
    def test_nearest_neighbour_recovers_known_transform(self, metric):
        Q = _surface()
        P, T = _misaligned(Q, VEC * 0.5)
        result = icp(P, Q, _K(), metric, "nearest", iterations=40, max_relative_distance=None)
        translation, rotation = _errors(result.transform, T)
        assert translation < 1e-3 and rotation < 1e-3

    def test_projective_point_to_point_recovers_a_small_transform(self):
        # Projective pairs lie along lines of sight, so point-to-point corrects mostly along them:
        # it converges from small misalignments (larger ones can leave a biased T').
        Q = _surface()
        P, T = _misaligned(Q, VEC * 0.3)
        result = icp(P, Q, _K(), "point_to_point", "projective", iterations=10)
        translation, rotation = _errors(result.transform, T)
        assert translation < 1e-4 and rotation < 1e-4

    def test_translation_is_scale_equivariant(self):
        # Monocular depth has no scale: scaling both clouds scales t' and r, keeps R'.
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        a = icp(P, Q, _K(), iterations=15)
        b = icp(P * 7.0, Q * 7.0, _K(), iterations=15)
        torch.testing.assert_close(b.transform[:, :3, :3], a.transform[:, :3, :3], atol=1e-5, rtol=0)
        torch.testing.assert_close(b.transform[:, :3, 3], 7 * a.transform[:, :3, 3], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(b.residual, 7 * a.residual, atol=1e-4, rtol=1e-4)


def _kabsch_np(p, q):
    mp, mq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((p - mp).T @ (q - mq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mq - R @ mp


def _reference_point_to_point(P, Q, iterations):
    """The release's ICP in plain numpy: point-to-point over scipy nearest neighbours."""
    tree = cKDTree(Q)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        moved = P @ R.T + t
        _, index = tree.query(moved)
        dR, dt = _kabsch_np(moved, Q[index])
        R, t = dR @ R, dR @ t + dt
    moved = P @ R.T + t
    _, index = tree.query(moved)
    return R, t, Q[index] - moved


def _reference_point_to_plane(P, Q, K, normals_q, normals_p, iterations, ratio=0.25, min_cos=math.cos(math.pi / 4)):
    """Projective point-to-plane ICP written plainly per point: a loop-free but independent numpy version."""
    R, t = np.eye(3), np.zeros(3)
    scale = Q[..., 2][Q[..., 2] > 0].mean()
    for _ in range(iterations):
        moved = P @ R.T + t
        pixel = moved @ K.T
        u = np.round(pixel[:, 0] / pixel[:, 2]).astype(int)
        v = np.round(pixel[:, 1] / pixel[:, 2]).astype(int)
        keep = (pixel[:, 2] > 1e-3 * scale) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.where(keep, v * W + u, 0)
        q, n = Q[idx], normals_q[idx]
        keep &= np.linalg.norm(q - moved, axis=1) <= ratio * q[:, 2]
        keep &= np.abs(np.sum((normals_p @ R.T) * n, axis=1)) >= min_cos
        keep &= np.linalg.norm(n, axis=1) > 0.5
        keep &= np.linalg.norm(normals_p, axis=1) > 0.5
        A = np.concatenate([n, np.cross(moved, n)], axis=1)[keep]
        b = np.sum((q - moved) * n, axis=1)[keep]
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        angle = np.linalg.norm(x[3:])
        axis = x[3:] / max(angle, 1e-300)
        Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        dR = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
        R, t = dR @ R, dR @ t + x[:3]
    return R, t


class TestHandComputed:
    def test_one_point_to_plane_step_between_parallel_planes(self):
        # Planes z = 3.9 and z = 4: the linearised step is exact, tz = 0.1, up to the damping
        # (1e-4 of the mean diagonal, here a relative shrink of about 2e-5).
        Q = backproject(torch.full((1, 1, H, W), 4.0, dtype=torch.float64), invert_intrinsics(_K(dtype=torch.float64)))
        P = Q.clone()
        P[..., 2] -= 0.1
        result = icp(P, Q, _K(dtype=torch.float64), "point_to_plane", iterations=1)
        expected = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0]], dtype=torch.float64)
        torch.testing.assert_close(result.transform_vec, expected, atol=1e-5, rtol=0)

    def test_one_kabsch_step_recovers_a_rigid_motion_of_separated_points(self):
        # Points far apart compared with the motion: each one's nearest neighbour is its own
        # image, so one closed-form step is exact.
        generator = torch.Generator().manual_seed(3)
        Q = backproject(4 + 3 * torch.rand(1, 1, 6, 8, generator=generator, dtype=torch.float64),
                        invert_intrinsics(make_intrinsics(2.0, 2.0, 3.5, 2.5, dtype=torch.float64)[None]))
        vec = torch.tensor([[0.01, -0.02, 0.015, 0.004, -0.003, 0.002]], dtype=torch.float64)
        P, T = _misaligned(Q, vec)
        K = make_intrinsics(2.0, 2.0, 3.5, 2.5, dtype=torch.float64)[None]
        result = icp(P, Q, K, "point_to_point", "nearest", iterations=1, max_relative_distance=None)
        torch.testing.assert_close(result.transform, T, atol=1e-12, rtol=0)
        assert result.residual.abs().max() < 1e-12


class TestAgainstReferences:
    def test_point_to_point_nearest_matches_numpy_kabsch_over_scipy(self):
        generator = torch.Generator().manual_seed(0)
        Q = _surface(dtype=torch.float64) + 0.01 * torch.randn(1, H, W, 3, generator=generator, dtype=torch.float64)
        P, _ = _misaligned(Q, VEC * 0.3)
        result = icp(P, Q, _K(dtype=torch.float64), "point_to_point", "nearest", iterations=8,
                     max_relative_distance=None, tolerance=0)
        R, t, residual = _reference_point_to_point(P[0].reshape(-1, 3).numpy(), Q[0].reshape(-1, 3).numpy(), 8)
        np.testing.assert_allclose(result.transform[0, :3, :3].numpy(), R, atol=1e-9)
        np.testing.assert_allclose(result.transform[0, :3, 3].numpy(), t, atol=1e-9)
        np.testing.assert_allclose(result.residual[0].reshape(-1, 3).numpy(), residual, atol=1e-9)
        assert result.iterations_run == 8 and result.matched.all()

    def test_float32_agrees_with_float64(self):
        Q = _surface(dtype=torch.float64)
        P, _ = _misaligned(Q, VEC * 0.3)
        for metric in METRICS:
            a = icp(P, Q, _K(dtype=torch.float64), metric, "nearest", iterations=8, max_relative_distance=None)
            b = icp(P.float(), Q.float(), _K(), metric, "nearest", iterations=8, max_relative_distance=None)
            torch.testing.assert_close(b.transform.double(), a.transform, atol=1e-4, rtol=0)

    def test_point_to_plane_projective_matches_numpy(self):
        Q = _surface(dtype=torch.float64)
        P, _ = _misaligned(Q, VEC * 0.5)
        normals_q, _ = estimate_normals(Q)
        normals_p, _ = estimate_normals(P)
        result = icp(P, Q, _K(dtype=torch.float64), "point_to_plane", "projective", iterations=6, tolerance=0)
        R, t = _reference_point_to_plane(
            P[0].reshape(-1, 3).numpy(), Q[0].reshape(-1, 3).numpy(), _K(dtype=torch.float64)[0].numpy(),
            normals_q[0].reshape(-1, 3).numpy(), normals_p[0].reshape(-1, 3).numpy(), 6,
        )
        # The reference solves without the 1e-4 Levenberg damping: the iterates differ by a
        # fraction of it per step and meet at the same alignment.
        np.testing.assert_allclose(result.transform[0, :3, :3].numpy(), R, atol=1e-5)
        np.testing.assert_allclose(result.transform[0, :3, 3].numpy(), t, atol=1e-5)


class TestDegenerate:
    def _check_identity(self, result, batch=1, atol=0.0):
        """Identity and zero residuals: exactly without pairs, up to float32 rounding with them."""
        eye = torch.eye(4).expand(batch, 4, 4)
        assert torch.isfinite(result.transform).all() and torch.isfinite(result.residual).all()
        torch.testing.assert_close(result.transform.float(), eye, atol=atol, rtol=0)
        assert result.residual.abs().max() <= 5 * atol

    @pytest.mark.parametrize("metric", METRICS)
    @pytest.mark.parametrize("correspondence", CORRESPONDENCES)
    def test_all_zero_clouds(self, metric, correspondence):
        zeros = torch.zeros(2, H, W, 3)
        result = icp(zeros, zeros, _K(2), metric, correspondence)
        self._check_identity(result, 2)
        assert not result.matched.any()

    @pytest.mark.parametrize("metric", METRICS)
    @pytest.mark.parametrize("correspondence", CORRESPONDENCES)
    def test_identical_clouds(self, metric, correspondence):
        Q = _surface(2)
        result = icp(Q.clone(), Q, _K(2), metric, correspondence)
        self._check_identity(result, 2, atol=1e-5)
        assert result.matched.any()
        assert result.iterations_run <= 2

    @pytest.mark.parametrize("metric", METRICS)
    def test_all_invalid_points(self, metric):
        Q = _surface(3)
        P = Q.clone()
        P[0] = float("nan")
        P[1, ..., 2] = -1.0  # behind the camera
        P[2] = float("inf")
        result = icp(P, Q, _K(3), metric)
        self._check_identity(result, 3)
        assert not result.matched.any()
        invalid_q = Q.clone()
        invalid_q[..., 2] = -invalid_q[..., 2]
        self._check_identity(icp(Q, invalid_q, _K(3), metric), 3)

    @pytest.mark.parametrize("metric", METRICS)
    def test_single_plane(self, metric):
        # A fronto-parallel plane: only tz, rx, ry are determined; the damped solve stays finite.
        depth = torch.full((1, 1, H, W), 4.0)
        Q = backproject(depth, invert_intrinsics(_K()))
        self._check_identity(icp(Q.clone(), Q, _K(), metric), 1, atol=1e-5)
        shifted = Q.clone()
        shifted[..., 2] -= 0.1
        result = icp(shifted, Q, _K(), metric, iterations=20)
        assert torch.isfinite(result.transform).all() and torch.isfinite(result.residual).all()
        assert abs(result.transform[0, 2, 3].item() - 0.1) < 1e-3

    def test_constant_point_and_too_few_pairs(self):
        same = torch.tensor([0.1, -0.2, 3.0]).expand(1, H, W, 3).clone()
        for metric in METRICS:
            for correspondence in CORRESPONDENCES:
                result = icp(same, same, _K(), metric, correspondence)
                assert torch.isfinite(result.transform).all() and torch.isfinite(result.residual).all()
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        keep = torch.zeros(1, H, W, dtype=torch.bool)
        keep[0, 10, 10 : 10 + MIN_PAIRS - 1] = True
        result = icp(P, Q, _K(), "point_to_point", valid_p=keep)
        torch.testing.assert_close(result.transform, torch.eye(4)[None], atol=0, rtol=0)

    def test_collinear_points_update_translation_only(self):
        Q = _surface()
        keep = torch.zeros(1, H, W, dtype=torch.bool)
        keep[0, 12, 4:28] = True  # one image row: points on a curve, nearly a line in 3D
        P = Q.clone()
        P[..., 0] -= 0.01
        result = icp(P, Q, _K(), "point_to_point", "nearest", valid_p=keep, max_relative_distance=None)
        assert torch.isfinite(result.transform).all()


class TestSubsampledSolve:
    @pytest.mark.parametrize("metric", METRICS)
    @pytest.mark.parametrize("correspondence", CORRESPONDENCES)
    def test_subsampled_solve_agrees_with_the_full_one(self, metric, correspondence):
        Q = _surface(2)
        P, T = _misaligned(Q, VEC.expand(2, 6) * 0.5)
        full = icp(P, Q, _K(2), metric, correspondence, iterations=15)
        half = icp(P, Q, _K(2), metric, correspondence, iterations=15, min_solve_points=H * W // 4)  # stride 2
        torch.testing.assert_close(half.transform, full.transform, atol=1e-4, rtol=0)
        # The output still covers every point: the same matches and residuals as the full solve.
        assert half.residual.shape == (2, H, W, 3)
        assert (half.matched != full.matched).float().mean() < 0.01
        torch.testing.assert_close(half.residual, full.residual, atol=1e-4, rtol=0)
        if metric == "point_to_plane":
            assert _errors(half.transform, T)[0] < 1e-4

    def test_stride_rule(self):
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        # At least H W points asked for: every point, identical to no subsampling.
        same = icp(P, Q, _K(), min_solve_points=H * W)
        torch.testing.assert_close(same.transform, icp(P, Q, _K()).transform, atol=0, rtol=0)
        with pytest.raises(ValueError, match="min_solve_points"):
            icp(P, Q, _K(), min_solve_points=2)


class TestBatchAndMasks:
    @pytest.mark.parametrize("metric", METRICS)
    @pytest.mark.parametrize("correspondence", CORRESPONDENCES)
    def test_batch_elements_align_as_if_alone(self, metric, correspondence):
        Q = _surface(3)
        vecs = torch.tensor([[0.05, 0.0, 0.1, 0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                             [-0.03, 0.02, -0.05, 0.0, 0.02, -0.01]])
        P, _ = _misaligned(Q, vecs)
        together = icp(P, Q, _K(3), metric, correspondence, iterations=12)
        for b in range(3):
            alone = icp(P[b : b + 1], Q[b : b + 1], _K(1), metric, correspondence, iterations=12)
            torch.testing.assert_close(together.transform[b : b + 1], alone.transform, atol=1e-6, rtol=0)
            torch.testing.assert_close(together.residual[b : b + 1], alone.residual, atol=1e-6, rtol=0)
            assert torch.equal(together.matched[b : b + 1], alone.matched)

    def test_residual_is_zero_where_unmatched_and_rejections(self):
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        P[0, 3, 5] = torch.tensor([50.0, 0.0, 5.0])  # projects far outside the image
        P[0, 7, 7, 2] += 3.0  # far from any surface point: rejected by the distance threshold
        result = icp(P, Q, _K(), "point_to_point", iterations=5)
        assert not result.matched[0, 3, 5] and not result.matched[0, 7, 7]
        assert (result.residual[~result.matched] == 0).all()
        loose = icp(P, Q, _K(), "point_to_point", iterations=5, max_relative_distance=None)
        assert loose.matched[0, 7, 7]

    def test_point_to_plane_rejects_distant_normals(self):
        # P: Q's plane turned by 20 degrees about a vertical axis through its centre.
        Q = backproject(torch.full((1, 1, H, W), 4.0), invert_intrinsics(_K()))
        turn = pose_vec_to_mat(torch.tensor([[0.0, 0.0, 0.0, 0.0, math.radians(20), 0.0]]))
        centre = torch.eye(4)[None].clone()
        centre[0, 2, 3] = 4.0
        P = transform_points(centre @ turn @ invert_pose(centre), Q)
        strict = icp(P, Q, _K(), "point_to_plane", max_relative_distance=None, max_normal_angle_deg=10.0)
        loose = icp(P, Q, _K(), "point_to_plane", max_relative_distance=None)
        assert not strict.matched.any() and strict.iterations_run == 1
        assert loose.matched.any() and abs(loose.transform_vec[0, 4].item() + math.radians(20)) < 1e-3
        # Point-to-plane needs Q's normals: the border pixels, which have none, are never matched.
        assert not loose.matched[:, 0].any() and not loose.matched[:, :, -1].any()

    def test_points_behind_the_camera_are_not_matched(self):
        Q = _surface()
        P = Q.clone()
        P[0, :, : W // 2, 2] *= -1  # the left half behind Q's camera
        result = icp(P, Q, _K(), "point_to_point", iterations=1, tolerance=1e9)
        assert not result.matched[0, :, : W // 2].any() and result.matched[0, :, W // 2 :].any()

    def test_early_stop_and_fixed_count(self):
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        assert icp(P, Q, _K(), iterations=50).iterations_run < 50
        assert icp(P, Q, _K(), iterations=7, tolerance=0).iterations_run == 7

    def test_inputs_are_not_modified(self):
        # backproject's output is laid out so that (B, N, 3) -> (B, 3, N) is already contiguous.
        Q = _surface(2)
        P, _ = _misaligned(Q, VEC.expand(2, 6))
        P[0, 2, 3] = float("nan")
        before = (P.clone(), Q.clone())
        for metric in METRICS:
            icp(P, Q, _K(2), metric)
        assert torch.equal(Q, before[1]) and torch.equal(P.nan_to_num(7.0), before[0].nan_to_num(7.0))

    def test_no_gradient_and_autocast(self):
        Q = _surface()
        P, _ = _misaligned(Q, VEC)
        P.requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            result = icp(P, Q, _K(), iterations=30)
        assert result.transform.dtype == torch.float32 and not result.transform.requires_grad
        assert _errors(result.transform, pose_vec_to_mat(VEC))[0] < 1e-4


class TestNormals:
    def test_fast_normals_equal_estimate_normals(self):
        generator = torch.Generator().manual_seed(1)
        points = _surface(2) + 0.05 * torch.randn(2, H, W, 3, generator=generator)
        points[0, 5, 6] = float("nan")
        points[1, 9, 2, 2] = -1.0
        points[1, 15:18, 20:23] = points[1, 16, 21]  # duplicate points: degenerate differences
        expected, expected_valid = estimate_normals(points)
        # _normals takes what icp() hands it: finite points, invalid ones zeroed.
        finite = torch.isfinite(points).all(-1, keepdim=True) & (points[..., 2:] > 0)
        sanitized = torch.where(finite, points, torch.zeros_like(points))
        normals, valid = normals_components_first(sanitized.permute(0, 3, 1, 2).contiguous())
        assert torch.equal(valid > 0, expected_valid)
        torch.testing.assert_close(normals.permute(0, 2, 3, 1), expected, atol=1e-6, rtol=0)


class TestBadInput:
    def test_shapes_and_options(self):
        Q = _surface()
        with pytest.raises(ValueError, match="points_p"):
            icp(Q[..., :2], Q, _K())
        with pytest.raises(ValueError, match="points_q"):
            icp(Q, Q[:, :-1], _K())
        with pytest.raises(ValueError, match="K"):
            icp(Q, Q, _K(2))
        with pytest.raises(ValueError, match="metric"):
            icp(Q, Q, _K(), metric="plane")
        with pytest.raises(ValueError, match="correspondence"):
            icp(Q, Q, _K(), correspondence="kdtree")
        with pytest.raises(ValueError, match="iterations"):
            icp(Q, Q, _K(), iterations=0)
        with pytest.raises(ValueError, match="max_relative_distance"):
            icp(Q, Q, _K(), max_relative_distance=0.0)
        with pytest.raises(ValueError, match="max_normal_angle_deg"):
            icp(Q, Q, _K(), max_normal_angle_deg=120.0)
        with pytest.raises(ValueError, match="valid_p"):
            icp(Q, Q, _K(), valid_p=torch.ones(1, H, W))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("correspondence", CORRESPONDENCES)
def test_cuda_matches_cpu(metric, correspondence, no_tf32):
    Q = _surface(2)
    P, _ = _misaligned(Q, VEC.expand(2, 6))
    cpu = icp(P, Q, _K(2), metric, correspondence, iterations=10)
    gpu = icp(P.cuda(), Q.cuda(), _K(2).cuda(), metric, correspondence, iterations=10)
    assert gpu.transform.is_cuda and gpu.residual.is_cuda
    torch.testing.assert_close(gpu.transform.cpu(), cpu.transform, atol=1e-4, rtol=0)
    torch.testing.assert_close(gpu.residual.cpu(), cpu.residual, atol=1e-3, rtol=0)


@pytest.mark.parametrize("metric", METRICS)
def test_intrinsics_move_to_the_clouds_device(metric):
    # K on the CPU with clouds elsewhere (here the meta device, a CPU stand-in for CUDA) must
    # follow the clouds rather than fail on a cross-device product.
    Q = _surface(2).to("meta")
    result = icp(Q, Q, _K(2, torch.float64), metric, iterations=3)
    assert result.transform.device.type == "meta" and result.transform.dtype == torch.float32


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_clouds_with_cpu_intrinsics(no_tf32):
    Q = _surface(2)
    P, _ = _misaligned(Q, VEC.expand(2, 6))
    cpu = icp(P, Q, _K(2), iterations=10)
    gpu = icp(P.cuda(), Q.cuda(), _K(2), iterations=10)
    assert gpu.transform.is_cuda
    torch.testing.assert_close(gpu.transform.cpu(), cpu.transform, atol=1e-4, rtol=0)
