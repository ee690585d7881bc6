"""Procedural textures: functions of surface coordinates in metres, evaluated only at hit points.

Every texture is a deterministic function of where a point lies on a surface, so a surface looks
the same from every frame (the brightness-constancy assumption of the photometric loss). Detail
finer than a pixel's footprint is filtered out analytically (noise octaves fade out, stripes are
box-filtered) rather than left to alias, because aliasing would differ between frames.
"""

from __future__ import annotations

import numpy as np

# Each octave's lattice is rotated by this angle relative to the previous one, so the lattice
# axes of the octaves do not line up into visible grid artefacts.
_OCTAVE_ROTATION = np.deg2rad(37.0)
_LACUNARITY = 2.03


class ValueNoise:
    """Periodic value noise on a random lattice, and fractal sums of it.

    The lattice is a `size x size` table of uniform random values, so one octave repeats every
    `size` lattice cells; octaves at incommensurate frequencies and rotations hide the repetition.
    """

    def __init__(self, seed: int | np.random.Generator, size: int = 256) -> None:
        if size & (size - 1):
            raise ValueError(f"noise table size must be a power of two, got {size}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.size = size
        table = rng.random((size, size), dtype=np.float32)
        # One wrapped row and column, so the 4 lattice neighbours of a cell are at fixed offsets
        # from one flat index.
        self.padded = np.pad(table, ((0, 1), (0, 1)), mode="wrap").reshape(-1)
        # Each entry paired with its +y neighbour as one complex64, so one gather fetches two
        # lattice values (gathers dominate the cost of noise).
        pairs = np.stack([self.padded[:-1], self.padded[1:]], axis=1)
        self._pairs = np.ascontiguousarray(pairs).view(np.complex64)[:, 0]

    def lattice(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """The random value at integer lattice points (any integer arrays of one shape), in [0, 1)."""
        mask = self.size - 1
        return self.padded[(ix & mask) * (self.size + 1) + (iy & mask)]

    def noise(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One octave: smooth (C1) interpolation of the lattice at real coordinates, in [0, 1)."""
        xf = np.floor(x)
        yf = np.floor(y)
        fx = x - xf
        fy = y - yf
        mask = self.size - 1
        index = (xf.astype(np.int32) & mask) * (self.size + 1) + (yf.astype(np.int32) & mask)
        sx = fx * fx * (3.0 - 2.0 * fx)
        sy = fy * fy * (3.0 - 2.0 * fy)
        low = self._pairs[index]  # (v00, v01)
        high = self._pairs[index + (self.size + 1)]  # (v10, v11)
        top = low.real + sx * (high.real - low.real)
        bottom = low.imag + sx * (high.imag - low.imag)
        return top + sy * (bottom - top)

    def fbm(
        self,
        x: np.ndarray,
        y: np.ndarray,
        frequency: float,
        octaves: int,
        footprint: np.ndarray | None = None,
        gain: float = 0.5,
    ) -> np.ndarray:
        """Fractal sum of `octaves` octaves from `frequency` (cycles per metre) upward, in ~[0, 1].

        `footprint` is the size in metres of the surface patch one pixel sees; an octave fades to
        its mean (0.5) as its period approaches two footprints, so nothing finer than the pixel
        grid can resolve is drawn (it would alias differently in every frame).
        """
        total = np.zeros(np.shape(x), dtype=np.float32)
        norm = sum(gain**octave for octave in range(octaves))
        # float32 keeps sub-cell precision (< 1%) for the coordinates of these scenes (< 1 km).
        x = np.asarray(x, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        # The points still drawing detail; each octave needs a subset of the previous one's, so
        # the arrays shrink as octaves fade out (far points cost one or two octaves, not all).
        index = None
        fp = None if footprint is None else np.asarray(footprint, dtype=np.float32)
        cos_r, sin_r = np.cos(_OCTAVE_ROTATION), np.sin(_OCTAVE_ROTATION)
        a, b = frequency, 0.0  # octave coordinates: u = a x - b y, v = b x + a y
        for octave in range(octaves):
            octave_frequency = frequency * _LACUNARITY**octave
            weight = np.float32(gain**octave)
            if fp is not None:
                fade = np.clip(2.0 - 4.0 * octave_frequency * fp, 0.0, 1.0)
                active = fade > 0
                if not active.all():
                    if not active.any():
                        break
                    keep = np.nonzero(active)[0]
                    x, y, fp, fade = x[keep], y[keep], fp[keep], fade[keep]
                    index = keep if index is None else index[keep]
                weight = weight * fade
            u = np.float32(a) * x - np.float32(b) * y
            v = np.float32(b) * x + np.float32(a) * y
            # A per-octave offset decorrelates the octaves, which share one lattice table.
            value = weight * (self.noise(u + np.float32(17.3 * octave), v - np.float32(31.1 * octave)) - 0.5)
            if index is None:
                total += value
            else:
                total[index] += value
            a, b = (cos_r * a - sin_r * b) * _LACUNARITY, (sin_r * a + cos_r * b) * _LACUNARITY
        return 0.5 + total / np.float32(norm)


def _pulse_integral(x: np.ndarray, period, duty) -> np.ndarray:
    """Integral from 0 to x of a pulse train that is 1 on [0, duty * period) of every period."""
    cycles = np.floor(x / period)
    rest = x - cycles * period
    return cycles * duty * period + np.minimum(rest, duty * period)


def pulse(x: np.ndarray, period, duty, width: np.ndarray) -> np.ndarray:
    """Box-filtered pulse train: the fraction of [x - width/2, x + width/2] where the train is 1.

    The train is 1 on [k * period, (k + duty) * period) for every integer k. Filtering it over the
    pixel footprint `width` anti-aliases its edges exactly and turns too-fine stripes grey.
    """
    w = np.maximum(width, 1e-4)
    high = _pulse_integral(x + 0.5 * w, period, duty)
    low = _pulse_integral(x - 0.5 * w, period, duty)
    return ((high - low) / w).astype(np.float32)


def band(x: np.ndarray, low, high, width: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of the interval [low, high] (1 inside, 0 outside, ramps at the edges)."""
    w = np.maximum(width, 1e-4)
    overlap = np.minimum(x + 0.5 * w, high) - np.maximum(x - 0.5 * w, low)
    return np.clip(overlap / w, 0.0, 1.0).astype(np.float32)


def mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blend colours `a` and `b` (..., 3) by weights `t` (...), 0 -> a, 1 -> b."""
    t = np.asarray(t, dtype=np.float32)[..., None]
    return a + t * (b - a)
