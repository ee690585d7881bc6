import math

import numpy as np
import pytest

from vid2depth.eval.metrics import (
    METRIC_NAMES,
    average_metrics,
    compute_depth_metrics,
    depth_errors,
    depth_spread,
    garg_crop_mask,
    median_scale,
    valid_mask,
)


class TestGargCrop:
    def test_kitti_size(self):
        mask = garg_crop_mask(375, 1242)
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        assert (rows[0], rows[-1]) == (153, 370)
        assert (cols[0], cols[-1]) == (44, 1196)
        assert mask.sum() == (371 - 153) * (1197 - 44)

    def test_truncation_small(self):
        # 10 x 100: rows int(4.08)=4 .. int(9.92)=9, cols int(3.59)=3 .. int(96.4)=96.
        mask = garg_crop_mask(10, 100)
        assert mask[4:9, 3:96].all()
        assert mask.sum() == 5 * 93

    def test_bad_size(self):
        with pytest.raises(ValueError, match="positive"):
            garg_crop_mask(0, 5)


class TestDepthErrors:
    def test_hand_computed(self):
        gt = np.array([1.0, 2.0, 4.0])
        pred = np.array([1.0, 1.0, 5.0])
        m = depth_errors(gt, pred)
        assert m["abs_rel"] == pytest.approx((0 + 0.5 + 0.25) / 3)
        assert m["sq_rel"] == pytest.approx((0 + 1 / 2 + 1 / 4) / 3)
        assert m["rmse"] == pytest.approx(math.sqrt((0 + 1 + 1) / 3))
        assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(4 / 5) ** 2) / 3))
        # ratios 1, 2, 1.25: only the first is < 1.25; 2 < 1.5625? no; 2 < 1.953? no.
        assert m["a1"] == pytest.approx(1 / 3)
        assert m["a2"] == pytest.approx(2 / 3)
        assert m["a3"] == pytest.approx(2 / 3)

    def test_perfect(self):
        gt = np.array([3.0, 7.0])
        m = depth_errors(gt, gt.copy())
        assert m["abs_rel"] == m["rmse"] == m["rmse_log"] == 0
        assert m["a1"] == 1


class TestComputeDepthMetrics:
    def test_median_scaling_invariance(self):
        rng = np.random.default_rng(0)
        gt = rng.uniform(1, 70, size=(20, 30))
        gt[rng.random(gt.shape) < 0.5] = 0
        pred = gt * rng.uniform(0.8, 1.2, size=gt.shape) + 0.1
        a = compute_depth_metrics(gt, pred, crop=None)
        b = compute_depth_metrics(gt, pred * 37.5, crop=None)
        for name in METRIC_NAMES:
            assert a[name] == pytest.approx(b[name], rel=1e-9)
        assert b["scale"] == pytest.approx(a["scale"] / 37.5)

    def test_hand_computed_with_scale_and_clamp(self):
        gt = np.array([[0.0, 2.0], [4.0, 100.0]])  # 0 and 100 are outside (1e-3, 80)
        pred = np.array([[5.0, 1.0], [3.0, 1.0]])
        m = compute_depth_metrics(gt, pred, crop=None)
        # valid gt 2, 4 (median 3); pred 1, 3 (median 2): scale 1.5 -> 1.5, 4.5
        assert m["scale"] == pytest.approx(1.5)
        assert m["num_pixels"] == 2
        assert m["abs_rel"] == pytest.approx((0.5 / 2 + 0.5 / 4) / 2)
        assert m["rmse"] == pytest.approx(0.5)
        # the clamp to the cap: a huge prediction counts as max_depth
        m = compute_depth_metrics(np.array([[10.0]]), np.array([[1.0]]), median_scaling=False,
                                  crop=None, max_depth=50.0)
        assert m["abs_rel"] == pytest.approx(0.9)
        m = compute_depth_metrics(np.array([[10.0]]), np.array([[1000.0]]), median_scaling=False,
                                  crop=None, max_depth=50.0)
        assert m["abs_rel"] == pytest.approx(4.0)

    def test_no_valid_pixel_returns_none(self):
        gt = np.zeros((4, 4))
        assert compute_depth_metrics(gt, np.ones((4, 4)), crop=None) is None
        gt = np.full((10, 100), 5.0)
        gt[4:9, 3:96] = 0  # everything inside the crop is invalid
        assert compute_depth_metrics(gt, np.ones_like(gt)) is None

    def test_extra_mask(self):
        gt = np.array([[2.0, 4.0]])
        pred = np.array([[2.0, 1.0]])
        m = compute_depth_metrics(gt, pred, crop=None, median_scaling=False,
                                  extra_mask=np.array([[True, False]]))
        assert m["abs_rel"] == 0 and m["num_pixels"] == 1

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="resize"):
            compute_depth_metrics(np.ones((2, 2)), np.ones((2, 3)))
        with pytest.raises(ValueError, match="non-finite"):
            compute_depth_metrics(np.ones((2, 2)), np.full((2, 2), np.nan), crop=None)
        with pytest.raises(ValueError, match="crop"):
            valid_mask(np.ones((2, 2)), crop="eigen")
        with pytest.raises(ValueError, match="positive"):
            median_scale(np.ones(3), np.zeros(3))


class TestAverageMetrics:
    def test_excluded_counted_no_nan(self):
        a = compute_depth_metrics(np.array([[2.0]]), np.array([[1.0]]), crop=None)
        b = compute_depth_metrics(np.array([[2.0, 4.0]]), np.array([[1.0, 4.0]]), crop=None,
                                  median_scaling=False)
        avg = average_metrics([a, None, b])
        assert avg["count"] == 2 and avg["excluded"] == 1
        for name in METRIC_NAMES:
            assert avg[name] == pytest.approx((a[name] + b[name]) / 2)
            assert not math.isnan(avg[name])
        assert avg["scale_median"] == pytest.approx(1.5)
        assert avg["scale_std"] == pytest.approx(np.std([2.0, 1.0]) / 1.5)

    def test_all_excluded(self):
        avg = average_metrics([None, None])
        assert avg["count"] == 0 and avg["excluded"] == 2
        assert math.isnan(avg["abs_rel"])


class TestRegions:
    GT = np.array([[2.0, 4.0, 8.0, 0.0]])
    PRED = np.array([[2.0, 4.0, 32.0, 9.0]])
    MOVING = np.array([[False, False, True, True]])

    def test_hand_computed_with_the_images_scale(self):
        # Valid pixels gt 2, 4, 8 (the 0 is sky); medians 4 and 4: scale 1 for the whole image.
        # Moving: only gt 8 -> pred 32 counts; static: 2 -> 2 and 4 -> 4.
        for factor in (1.0, 2.0):  # a doubled prediction gets scale 1/2 from the whole image
            m = compute_depth_metrics(self.GT, self.PRED * factor, crop=None,
                                      regions={"moving": self.MOVING, "static": ~self.MOVING})
            assert m["scale"] == pytest.approx(1 / factor)
            moving, static = m["regions"]["moving"], m["regions"]["static"]
            assert moving["num_pixels"] == 1 and static["num_pixels"] == 2
            assert moving["abs_rel"] == pytest.approx(3.0) and moving["rmse"] == pytest.approx(24.0)
            assert moving["a1"] == 0 and moving["median_ratio"] == pytest.approx(4.0)
            assert static["abs_rel"] == 0 and static["rmse"] == 0 and static["a1"] == 1
            assert static["median_ratio"] == pytest.approx(1.0)

    def test_average_over_the_images_that_have_the_region(self):
        regions = {"moving": self.MOVING, "static": ~self.MOVING}
        with_car = compute_depth_metrics(self.GT, self.PRED, crop=None, regions=regions)
        no_car = compute_depth_metrics(self.GT, self.PRED, crop=None,
                                       regions={"moving": np.zeros_like(self.MOVING), "static": np.ones_like(self.MOVING)})
        assert no_car["regions"]["moving"] is None
        averaged = average_metrics([with_car, no_car])
        moving = averaged["regions"]["moving"]
        assert moving["count"] == 1 and moving["excluded"] == 1 and moving["abs_rel"] == pytest.approx(3.0)
        static = averaged["regions"]["static"]
        # static of no_car: pixels 2, 4, 32 vs 2, 4, 8: abs_rel (0 + 0 + 3) / 3 = 1
        assert static["count"] == 2 and static["abs_rel"] == pytest.approx((0.0 + 1.0) / 2)
        assert "regions" not in average_metrics([compute_depth_metrics(self.GT, self.PRED, crop=None)])

    def test_bad_region_shape(self):
        with pytest.raises(ValueError, match="region 'moving'"):
            compute_depth_metrics(self.GT, self.PRED, crop=None, regions={"moving": np.ones((2, 2), bool)})


class TestDepthSpread:
    def test_hand_computed(self):
        # 1, 3: mean 2, population std 1 -> 0.5; the mask keeps 2, 2, 8: mean 4, std sqrt(8) -> 0.7071
        assert depth_spread(np.array([[1.0, 3.0]])) == pytest.approx(0.5)
        depth = np.array([[2.0, 2.0], [8.0, 100.0]])
        assert depth_spread(depth, np.array([[True, True], [True, False]])) == pytest.approx(math.sqrt(8) / 4)

    def test_constant_is_zero_and_scale_does_not_matter(self):
        assert depth_spread(np.full((4, 5), 7.0)) == 0.0
        depth = np.random.default_rng(0).uniform(1, 50, (6, 8))
        assert depth_spread(3.5 * depth) == pytest.approx(depth_spread(depth))

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match=r"\(H, W\)"):
            depth_spread(np.ones(3))
        with pytest.raises(ValueError, match="at least one pixel"):
            depth_spread(np.ones((2, 2)), np.zeros((2, 2), bool))
        with pytest.raises(ValueError, match="positive mean"):
            depth_spread(np.zeros((2, 2)))
