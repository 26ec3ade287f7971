"""What lies on the tissue that is not an instrument: suture thread, a needle, gauze, clips.

Each procedure leaves its own things in the field (a fundoplication's wrap stitches, a prostatectomy's
anastomosis suture and its needle, the clips on a gastrectomy's ligated vessels, gauze swabs), and a network
that has seen only bare tissue calls them instrument. They are painted into the tissue's texture maps
(:class:`~tipseg.synth.tissue.TissueMaps`: albedo, wetness and micro-relief), so they move with the tissue,
are hidden by instruments and folds exactly as the tissue is, and cost nothing per frame. They are not
labelled: like tissue they are background (label 0).

Why painted rather than meshed: a 0.3 mm thread is one or two pixels at the benchmark's 640x480 and a few
texels of the 0.1 mm maps; as a mesh it would cost a ray-cast surface per strand for no visible difference.
The needle and clips do stand proud of the tissue by a fraction of a millimetre; the relief map gives them
their edge highlight. Drawing uses OpenCV's anti-aliased polylines and polygons.
"""

from __future__ import annotations

import cv2
import numpy as np

from tipseg.synth.noise import value_noise
from tipseg.synth.profiles import DistractorProfile
from tipseg.synth.tissue import TissueMaps

#: Where things are placed: within this radius (m) of the field's centre, where the instruments work.
_PLACE_RADIUS = 0.03
#: Colours (display RGB): violet braided absorbable suture, blue monofilament, needle steel, titanium
#: clip, purple polymer (Hem-o-lok type) clip, white gauze.
SUTURE_RGB = ((0.36, 0.22, 0.52), (0.16, 0.28, 0.55))
NEEDLE_RGB = (0.62, 0.62, 0.64)
CLIP_RGB = ((0.58, 0.58, 0.60), (0.45, 0.25, 0.55))
GAUZE_RGB = (0.90, 0.88, 0.84)


def _to_texels(maps: TissueMaps, xy: np.ndarray) -> np.ndarray:
    """World (x, y) metres -> texel (column, row) as OpenCV's fixed-point polyline points (shift 4)."""
    return np.round((np.asarray(xy) + maps.half) / maps.texel * 16).astype(np.int32)


def _walk(rng: np.random.Generator, start, length: float, wander: float, steps: int = 60) -> np.ndarray:
    heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0.0, wander, steps))
    step = length / steps
    return np.vstack([start, start + np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * step, 0)])


class _Painter:
    """Accumulates coverage masks and blends them into the maps (albedo, wet, relief)."""

    def __init__(self, maps: TissueMaps):
        self.maps = maps
        self.size = maps.albedo.shape[0]
        self.relief = np.zeros((self.size, self.size), np.float32)

    def mask(self) -> np.ndarray:
        return np.zeros((self.size, self.size), np.float32)

    def line(self, mask: np.ndarray, xy: np.ndarray, width_m: float) -> None:
        cv2.polylines(mask, [_to_texels(self.maps, xy)], False, 1.0, max(1, round(width_m / self.maps.texel)),
                      lineType=cv2.LINE_AA, shift=4)

    def blend(self, mask: np.ndarray, rgb, wet: float, height_m: float) -> None:
        m = np.clip(mask, 0.0, 1.0)
        a = self.maps.albedo
        a[:] = a * (1 - m[..., None]) + np.asarray(rgb, np.float32) * m[..., None]
        self.maps.wet[:] = self.maps.wet * (1 - m) + wet * m
        self.relief += height_m * m

    def finish(self) -> None:
        """Add the painted relief's slopes to the bump map (soft edges: a thread is round)."""
        if not self.relief.any():
            return
        r = cv2.GaussianBlur(self.relief, (0, 0), 1.0)
        gy, gx = np.gradient(r, self.maps.texel)
        self.maps.bump_grad[..., 0] += gx
        self.maps.bump_grad[..., 1] += gy


def paint_distractors(maps: TissueMaps, profile: DistractorProfile, rng: np.random.Generator) -> dict[str, int]:
    """Paint the procedure's suture strands, needle, gauze and clips into ``maps`` (in place); return counts."""
    p = _Painter(maps)
    centre = lambda: rng.uniform(-1, 1, 2) * _PLACE_RADIUS / np.sqrt(2)
    counts = {"suture": 0, "needle": 0, "gauze": 0, "clips": 0}

    if rng.random() < profile.gauze_probability:  # a swab: woven, blood-soaked in places, dry and matte
        c, r = centre(), rng.uniform(0.008, 0.016, 2)
        m = p.mask()
        cv2.ellipse(m, tuple(int(v) for v in _to_texels(maps, c) // 16), tuple(int(v) for v in np.round(r / maps.texel)),
                    float(rng.uniform(0, 180)), 0, 360, 1.0, -1, lineType=cv2.LINE_AA)
        edge = 0.6 + 0.4 * np.clip(value_noise(rng, m.shape, 1.5e-3 / maps.texel) + 0.5, 0, 1)  # frayed
        m = cv2.GaussianBlur(m * edge, (0, 0), 2.0)
        yy, xx = np.mgrid[0:m.shape[0], 0:m.shape[1]] * maps.texel
        weave = 0.85 + 0.15 * (np.sin(2 * np.pi * xx / 0.0008) * np.sin(2 * np.pi * yy / 0.0008)) ** 2
        soak = np.clip(value_noise(rng, m.shape, 4e-3 / maps.texel), 0, 1)[..., None]
        rgb = (np.asarray(GAUZE_RGB, np.float32) * weave[..., None]) * (1 - 0.7 * soak) + \
            np.array([0.45, 0.06, 0.05], np.float32) * 0.7 * soak
        sel = m > 1e-3
        p.maps.albedo[sel] = p.maps.albedo[sel] * (1 - m[sel, None]) + rgb[sel] * m[sel, None]
        p.maps.wet[sel] *= 1 - m[sel]
        p.relief += 0.0006 * m * weave
        counts["gauze"] = 1

    for _ in range(int(rng.poisson(profile.suture_strands))):  # threads lying across the tissue, glinting
        m = p.mask()
        p.line(m, _walk(rng, centre(), rng.uniform(0.015, 0.045), wander=0.08), 0.00035)
        p.blend(m, SUTURE_RGB[int(rng.integers(len(SUTURE_RGB)))], wet=1.2, height_m=0.0003)
        counts["suture"] += 1

    if rng.random() < profile.needle_probability:  # a 3/8-circle curved needle, bright steel
        c, radius = centre(), rng.uniform(0.006, 0.009)
        a0 = rng.uniform(0, 2 * np.pi)
        a = a0 + np.linspace(0, 0.75 * np.pi, 40)
        arc = c + radius * np.stack([np.cos(a), np.sin(a)], 1)
        m = p.mask()
        p.line(m, arc, 0.0007)
        p.blend(m, NEEDLE_RGB, wet=1.5, height_m=0.0006)
        tail = _walk(rng, arc[0], rng.uniform(0.01, 0.03), wander=0.1)  # its thread
        m = p.mask()
        p.line(m, tail, 0.00035)
        p.blend(m, SUTURE_RGB[0], wet=1.2, height_m=0.0003)
        counts["needle"] = 1

    for _ in range(int(rng.poisson(profile.clips))):  # ligation clips: short bars, in pairs on a vessel
        c, angle = centre(), rng.uniform(0, np.pi)
        rgb = CLIP_RGB[int(rng.random() < profile.polymer_clip_share)]
        d = np.array([np.cos(angle), np.sin(angle)])
        n = np.array([-d[1], d[0]])
        for k in range(2):
            mid = c + n * 0.0025 * k
            m = p.mask()
            p.line(m, np.stack([mid - d * 0.0035, mid + d * 0.0035]), 0.0011)
            p.blend(m, rgb, wet=1.4, height_m=0.0007)
        counts["clips"] += 1

    p.finish()
    np.clip(maps.albedo, 0, 1, out=maps.albedo)
    return counts
