"""Seeded procedural noise: value-noise fields in 2-D and smooth random signals in time.

Neither numpy, scipy nor OpenCV ships a fractal-noise or band-limited-signal generator, so these
two small ones are written here on top of them: a field is white noise on a coarse grid upsampled
with OpenCV's bicubic resize (the classic value-noise construction), summed over octaves; a signal
is a sum of a few random sinusoids, so it can be evaluated at any time (frames and kinematics rows
are sampled at different, jittered instants of the same motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise of unit std with features about ``cell`` pixels across, float32 (H, W)."""
    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell)) + 3), max(2, int(np.ceil(w / cell)) + 3)
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    # resize the coarse grid so that one coarse cell spans `cell` output pixels, then crop
    big = cv2.resize(coarse, (round(gw * cell), round(gh * cell)), interpolation=cv2.INTER_CUBIC)
    oy = int(rng.integers(0, max(1, big.shape[0] - h + 1)))
    ox = int(rng.integers(0, max(1, big.shape[1] - w + 1)))
    out = big[oy : oy + h, ox : ox + w]
    if out.shape != (h, w):  # tiny shapes: pad by resizing
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)
    s = float(out.std())
    return (out - out.mean()) / (s if s > 0 else 1.0)


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float, octaves: int = 4,
                  persistence: float = 0.5) -> np.ndarray:
    """Sum of value-noise octaves (cell, cell/2, ...), amplitudes ``persistence**i``; unit std."""
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for i in range(octaves):
        c = cell / (2**i)
        if c < 1.0:
            break
        out += amp * value_noise(rng, shape, c)
        amp *= persistence
    return out / float(out.std() or 1.0)


def quantile_mask(field: np.ndarray, fraction: float, softness: float = 0.15) -> np.ndarray:
    """A soft mask in [0, 1] covering about ``fraction`` of ``field`` (its top values)."""
    if fraction <= 0:
        return np.zeros_like(field)
    if fraction >= 1:
        return np.ones_like(field)
    thr = float(np.quantile(field, 1.0 - fraction))
    return np.clip(0.5 + (field - thr) / (2 * softness), 0.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class SmoothSignal:
    """A band-limited random signal ``s(t) = offset + sum_i a_i sin(2 pi f_i t + phi_i)``.

    Its std is ``amplitude`` (the terms' amplitudes are normalised), frequencies are drawn
    log-uniformly in ``[f_low, f_high]`` Hz.
    """

    offset: float
    amplitudes: np.ndarray
    freqs: np.ndarray
    phases: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float, f_low: float, f_high: float,
               terms: int = 4, offset: float = 0.0) -> SmoothSignal:
        freqs = np.exp(rng.uniform(np.log(f_low), np.log(f_high), terms))
        a = rng.uniform(0.5, 1.0, terms)
        a = a * amplitude * np.sqrt(2.0) / np.sqrt(np.sum(a**2))  # std of sum(a_i sin) = |a| / sqrt 2
        return cls(float(offset), a, freqs, rng.uniform(0, 2 * np.pi, terms))

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return self.offset + np.sum(self.amplitudes * np.sin(2 * np.pi * self.freqs * t[..., None] + self.phases), axis=-1)
