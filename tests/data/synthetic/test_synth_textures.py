"""Procedural textures: exact box filtering, noise range, determinism, level of detail."""

from __future__ import annotations

import numpy as np
import pytest

from vid2depth.data.synthetic.textures import ValueNoise, band, mix, pulse


def _numeric_average(fn, x, width, samples=20001):
    offsets = np.linspace(-0.5, 0.5, samples)[:, None] * width
    return fn(x[None, :] + offsets).mean(axis=0)


class TestPulse:
    def test_matches_numeric_box_filter(self):
        rng = np.random.default_rng(0)
        x = rng.uniform(-20, 20, 50)
        width = rng.uniform(0.01, 3.0, 50)
        period, duty = 0.7, 0.3
        train = lambda t: ((t / period) % 1.0 < duty).astype(np.float64)  # noqa: E731
        np.testing.assert_allclose(pulse(x, period, duty, width), _numeric_average(train, x, width), atol=2e-3)

    def test_wide_filter_gives_the_duty_cycle(self):
        x = np.linspace(0, 10, 7)
        np.testing.assert_allclose(pulse(x, 0.5, 0.2, np.full(7, 100.0)), 0.2, atol=0.01)

    def test_narrow_filter_gives_the_train(self):
        np.testing.assert_array_equal(pulse(np.array([0.05, 0.25, 1.05]), 1.0, 0.1, np.full(3, 1e-3)), [1, 0, 1])


class TestBand:
    def test_matches_numeric_box_filter(self):
        x = np.linspace(-2, 3, 41)
        width = np.full_like(x, 0.8)
        inside = lambda t: ((t >= -0.5) & (t <= 1.2)).astype(np.float64)  # noqa: E731
        np.testing.assert_allclose(band(x, -0.5, 1.2, width), _numeric_average(inside, x, width), atol=1e-3)

    def test_adjacent_bands_sum_to_one(self):
        x = np.linspace(-5, 5, 101)
        w = np.full_like(x, 0.3)
        total = band(x, -np.inf, -1.0, w) + band(x, -1.0, 2.0, w) + band(x, 2.0, np.inf, w)
        np.testing.assert_allclose(total, 1.0, atol=1e-6)


class TestValueNoise:
    def test_hits_the_lattice_at_integers_and_is_periodic(self):
        noise = ValueNoise(3, size=16)
        ix, iy = np.array([0, 5, 15]), np.array([2, 9, 0])
        np.testing.assert_allclose(noise.noise(ix.astype(np.float32), iy.astype(np.float32)), noise.lattice(ix, iy))
        x = np.random.default_rng(1).uniform(0, 16, (2, 100)).astype(np.float32)
        np.testing.assert_allclose(noise.noise(x[0] + 16, x[1] - 32), noise.noise(x[0], x[1]), atol=1e-4)

    def test_fbm_range_and_determinism(self):
        x, y = np.random.default_rng(2).uniform(-300, 300, (2, 5000))
        a = ValueNoise(7).fbm(x, y, 1.3, 5)
        assert a.min() >= 0.0 and a.max() <= 1.0 and a.std() > 0.05
        np.testing.assert_array_equal(a, ValueNoise(7).fbm(x, y, 1.3, 5))
        assert not np.allclose(a, ValueNoise(8).fbm(x, y, 1.3, 5))

    def test_detail_below_the_footprint_fades_to_the_mean(self):
        x, y = np.random.default_rng(3).uniform(0, 50, (2, 1000))
        noise = ValueNoise(0)
        np.testing.assert_allclose(noise.fbm(x, y, 4.0, 4, np.full(1000, 10.0, dtype=np.float32)), 0.5)
        coarse = noise.fbm(x, y, 4.0, 1)
        # Sub-pixel octaves filtered out leave exactly the coarse octave (scaled by the weights).
        filtered = noise.fbm(x, y, 4.0, 3, np.full(1000, 0.0625, dtype=np.float32))  # octave 0 kept whole
        np.testing.assert_allclose(filtered - 0.5, (coarse - 0.5) / (1 + 0.5 + 0.25), atol=1e-5)

    def test_table_size_must_be_a_power_of_two(self):
        with pytest.raises(ValueError, match="power of two"):
            ValueNoise(0, size=100)


def test_mix_blends_colours():
    a, b = np.zeros((2, 3), np.float32), np.ones((2, 3), np.float32)
    np.testing.assert_allclose(mix(a, b, np.array([0.0, 0.25])), [[0, 0, 0], [0.25, 0.25, 0.25]])
