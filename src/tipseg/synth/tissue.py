"""The tissue: a height-field surface mesh (organs, folds, crevices) and its texture maps.

World frame: metres, z up out of the tissue; the surface is ``z = h(x, y)`` over a square field
centred on the origin, rising into walls at the rim so a tilted endoscope sees tissue, not void.
The mesh (1 mm cells by default) goes into the same Open3D raycasting scene as the instruments, so
folds hide tips and jaws can press into the surface. Fine detail (vessels, fat lobules, capillaries,
wet micro-relief) lives in texture maps over the central part of the field, looked up at the ray
hits' (x, y) (a height field needs no UV unwrapping).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy import ndimage

from tipseg.synth.noise import fractal_noise, quantile_mask, value_noise
from tipseg.synth.profiles import TissueProfile


@dataclass
class TissueMaps:
    """Texture maps over ``[-half, half]^2`` (row = y, column = x), ``texel`` metres per texel."""

    half: float
    texel: float
    albedo: np.ndarray  # (T, T, 3) float32 in [0, 1]
    wet: np.ndarray  # (T, T) specular weight (0 dry .. ~1.5 pooled blood)
    bump_grad: np.ndarray  # (T, T, 2) d(bump height)/dx, d/dy (dimensionless slopes)
    cavity: np.ndarray  # (T, T) ambient occlusion in [0, 1] (1 = open)

    def sample(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        """Bilinear look-up at (N, 2) world points; outside the maps they mirror (no seams, no void)."""
        n = len(xy)
        cols = 1024  # cv2.remap wants maps below 32767 on a side: lay the points out in rows
        pad = (-n) % cols
        u = np.pad((xy[:, 0] + self.half) / self.texel - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)
        v = np.pad((xy[:, 1] + self.half) / self.texel - 0.5, (0, pad)).astype(np.float32).reshape(-1, cols)

        def look(img):
            out = cv2.remap(img, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            return out.reshape(n + pad, -1)[:n] if img.ndim == 3 else out.reshape(n + pad)[:n]

        return {"albedo": look(self.albedo), "wet": look(self.wet), "bump_grad": look(self.bump_grad),
                "cavity": look(self.cavity)}


@dataclass
class Tissue:
    """The surface (heights on a grid), its Open3D mesh, vertex normals and texture maps."""

    half: float  # the height field spans [-half, half]^2 metres
    cell: float
    heights: np.ndarray  # (n, n) metres; row = y index, column = x index
    vertices: np.ndarray  # (n*n, 3) float32
    triangles: np.ndarray  # (m, 3) uint32
    vertex_normals: np.ndarray  # (n*n, 3) float32, unit
    maps: TissueMaps

    def height_at(self, xy) -> np.ndarray:
        """Surface height at (N, 2) world points (bilinear; clamped at the field's edge)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        col = (xy[:, 0] + self.half) / self.cell
        row = (xy[:, 1] + self.half) / self.cell
        return ndimage.map_coordinates(self.heights, [row, col], order=1, mode="nearest")

    def mesh(self) -> o3d.geometry.TriangleMesh:
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
                                      o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        m.vertex_normals = o3d.utility.Vector3dVector(self.vertex_normals.astype(np.float64))
        return m


def _curve(rng: np.random.Generator, start, heading, steps: int, step: float, wander: float) -> np.ndarray:
    """A random-walk polyline (in pixels): heading changes by N(0, wander) radians per step."""
    headings = heading + np.cumsum(rng.normal(0.0, wander, steps))
    d = np.stack([np.cos(headings), np.sin(headings)], axis=1) * step
    return np.vstack([start, start + np.cumsum(d, axis=0)])


def _fold_field(rng: np.random.Generator, n: int, count: int, cell: float) -> np.ndarray:
    """Distance (metres) from each grid cell to the nearest of ``count`` random fold lines."""
    canvas = np.full((n, n), 255, np.uint8)
    for _ in range(count):
        start = rng.uniform(0.15 * n, 0.85 * n, 2)
        pts = _curve(rng, start, rng.uniform(0, 2 * np.pi), steps=int(rng.integers(15, 40)),
                     step=n / 60.0, wander=0.15)
        cv2.polylines(canvas, [np.round(pts).astype(np.int32)], False, 0, 1)
    return cv2.distanceTransform(canvas, cv2.DIST_L2, 5) * cell


def _heights(p: TissueProfile, rng: np.random.Generator, n: int, half: float):
    """The height field (metres) and the organ mask on an n x n grid over [-half, half]^2."""
    cell = 2 * half / (n - 1)
    y, x = np.mgrid[0:n, 0:n] * cell - half
    r = np.hypot(x, y)
    h = 0.004 * fractal_noise(rng, (n, n), cell=0.05 / cell, octaves=3)  # broad undulation
    h += p.roughness_mm * 1e-3 * fractal_noise(rng, (n, n), cell=0.008 / cell, octaves=3)
    for _ in range(p.organ_count):  # organ bulges
        c = rng.uniform(-0.07, 0.07, 2)
        rad = rng.uniform(0.025, 0.05)
        h += p.organ_height_mm * 1e-3 * rng.uniform(0.4, 1.0) * np.exp(-(((x - c[0]) ** 2 + (y - c[1]) ** 2) / rad**2))
    organ_field = fractal_noise(rng, (n, n), cell=0.04 / cell, octaves=2)
    organ = quantile_mask(organ_field, p.organ_fraction, softness=0.08)
    organ = cv2.GaussianBlur(organ, (0, 0), 0.002 / cell)
    h += 0.006 * organ  # the second organ stands proud; its edge makes a crevice
    if p.fold_count:
        d = _fold_field(rng, n, p.fold_count, cell)
        w = 0.0025
        fold = np.exp(-((d / w) ** 2)) - 0.35 * np.exp(-(((d - 1.8 * w) / (0.6 * w)) ** 2))
        h += p.fold_height_mm * 1e-3 * cv2.GaussianBlur(fold.astype(np.float32), (0, 0), 0.0012 / cell)  # no stair steps
    h -= np.median(h[r < 0.04])  # the working area sits at z ~ 0
    h += 0.05 * np.clip((r - 0.085) / 0.06, 0.0, None) ** 2  # the cavity wall
    return h.astype(np.float64), organ


def _grid_mesh(heights: np.ndarray, half: float):
    n = heights.shape[0]
    cell = 2 * half / (n - 1)
    y, x = np.mgrid[0:n, 0:n] * cell - half
    verts = np.stack([x, y, heights], axis=-1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(n * n, dtype=np.uint32).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])  # counter-clockwise from +z
    gy, gx = np.gradient(heights, cell)
    nrm = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1).reshape(-1, 3)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return verts, tris, nrm.astype(np.float32)


def _vessel_trees(rng: np.random.Generator, size: int, texel: float, density: float) -> np.ndarray:
    """Branching vessel trees, alpha in [0, 1] (trunks ~0.5 mm wide and strong, twigs faint)."""
    canvas = np.zeros((size, size), np.float32)
    trees = round(density * 70 * (size * texel / 0.18) ** 2)
    for _ in range(trees):
        trunk = rng.uniform(0.25, 0.6) * 1e-3 / texel  # width in texels
        stack = [(rng.uniform(0, size, 2), rng.uniform(0, 2 * np.pi), trunk, 0)]
        while stack:
            start, heading, width, depth = stack.pop()
            seg_len = rng.uniform(0.003, 0.008) / texel * (0.85**depth)
            pts = _curve(rng, start, heading, steps=10, step=seg_len / 10, wander=0.18)
            alpha = float(np.clip(0.35 + 0.12 * width, 0.35, 0.95))
            cv2.polylines(canvas, [np.round(pts).astype(np.int32)], False, alpha, max(1, round(width)),
                          lineType=cv2.LINE_AA)
            if depth < 7 and width > 0.7:
                end_heading = float(np.arctan2(*(pts[-1] - pts[-2])[::-1]))
                stack.append((pts[-1], end_heading + rng.normal(0, 0.15), width * rng.uniform(0.8, 0.95), depth + 1))
                if rng.random() < 0.8:  # a side branch
                    side = rng.choice([-1, 1]) * rng.uniform(0.5, 1.1)
                    stack.append((pts[-1], end_heading + side, width * rng.uniform(0.45, 0.7), depth + 1))
    return np.clip(cv2.GaussianBlur(canvas, (0, 0), 0.7), 0.0, 1.0)


def _capillaries(rng: np.random.Generator, size: int, px: float) -> np.ndarray:
    """A dense irregular net of fine vessels: ridges (zero crossings) of two noise octaves, patchy."""
    net = np.zeros((size, size), np.float32)
    for cell, power, weight in ((4.0, 10, 0.7), (1.6, 14, 0.5)):
        n = value_noise(rng, (size, size), cell * px) + 0.3 * value_noise(rng, (size, size), cell * px / 2.5)
        net = np.maximum(net, weight * np.clip(1.0 - np.abs(n), 0.0, 1.0) ** power)
    patchy = np.clip(0.45 + 0.6 * value_noise(rng, (size, size), 12 * px), 0.0, 1.0)
    return net * patchy


def _striation(rng: np.random.Generator, size: int, px: float) -> np.ndarray:
    """Fine fibres of connective tissue: noise stretched about 12:1 along a direction that turns slowly
    over the field, in [-1, 1] (zero mean); patchy, as membranes show them in places."""
    across = value_noise(rng, (size, max(2, size // 12)), 0.35 * px)  # ~0.35 mm across, ~4 mm along
    streaks = cv2.resize(across, (size, size), interpolation=cv2.INTER_LINEAR)
    angle = float(rng.uniform(0.0, 180.0))
    rot = cv2.getRotationMatrix2D((size / 2, size / 2), angle, 1.0)
    streaks = cv2.warpAffine(streaks, rot, (size, size), borderMode=cv2.BORDER_REFLECT)
    patchy = np.clip(0.5 + 0.7 * value_noise(rng, (size, size), 10 * px), 0.0, 1.0)
    return np.clip(streaks / 2.0, -1.0, 1.0) * patchy


def _maps(p: TissueProfile, rng: np.random.Generator, heights: np.ndarray, organ: np.ndarray, half: float,
          map_half: float, texel: float) -> TissueMaps:
    size = round(2 * map_half / texel)
    n = heights.shape[0]
    cell = 2 * half / (n - 1)
    # the part of the height grid under the maps, resampled to texels (for cavities and organ colour)
    lo = round((half - map_half) / cell)
    hi = n - lo
    h_tex = cv2.resize(heights[lo:hi, lo:hi].astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
    organ_tex = cv2.resize(organ[lo:hi, lo:hi], (size, size), interpolation=cv2.INTER_LINEAR)
    px = 1e-3 / texel  # texels per millimetre

    base = np.asarray(p.base_rgb, np.float32)
    slow = fractal_noise(rng, (size, size), cell=30 * px, octaves=3)
    albedo = base * (1.0 + p.colour_variation * slow)[..., None]
    hue = fractal_noise(rng, (size, size), cell=15 * px, octaves=2)  # redder / paler patches
    albedo *= (1.0 + 0.5 * p.colour_variation * hue[..., None] * np.array([0.3, -1.0, -0.8], np.float32))
    albedo = albedo * (1 - organ_tex[..., None]) + np.asarray(p.organ_rgb, np.float32) * (
        1.0 + 0.5 * p.colour_variation * slow[..., None]) * organ_tex[..., None]

    # fat: lobulated yellow patches, slightly raised and glistening
    fat = quantile_mask(fractal_noise(rng, (size, size), cell=12 * px, octaves=3), p.fat_fraction, softness=0.6)
    lobules = np.clip(0.5 + 0.5 * np.abs(value_noise(rng, (size, size), 2.0 * px)), 0.0, 1.0)
    fat_rgb = np.asarray(p.fat_rgb, np.float32) * (0.85 + 0.15 * lobules)[..., None]
    albedo = albedo * (1 - fat[..., None]) + fat_rgb * fat[..., None]

    # vessels: branching trees plus a dense capillary net (ridges of band-limited noise)
    trees = _vessel_trees(rng, size, texel, p.vessel_density)
    capillary = _capillaries(rng, size, px) * min(1.0, 0.8 * p.vessel_density)
    vessels = np.maximum(trees, capillary) * (1.0 - 0.75 * fat)
    albedo = albedo * (1 - vessels[..., None]) + np.asarray(p.vessel_rgb, np.float32) * vessels[..., None]

    # cavities: crevices and folds are darker (ambient occlusion from the local height deficit)
    deficit = cv2.GaussianBlur(h_tex, (0, 0), 3 * px) - h_tex
    cavity = np.clip(1.0 - deficit / 0.005, 0.6, 1.0).astype(np.float32)
    shadow = np.asarray(p.shadow_rgb, np.float32)
    dark = (1.0 - cavity)[..., None] / 0.45
    albedo = albedo * (1 - dark) + albedo * shadow * dark * 1.3

    # blood: pools in low places, smeared elsewhere
    blood = quantile_mask(fractal_noise(rng, (size, size), cell=4 * px, octaves=4) + 300.0 * deficit,
                          p.blood_fraction, softness=0.6)
    albedo = albedo * (1 - blood[..., None]) + np.asarray(p.blood_rgb, np.float32) * blood[..., None]

    # wet micro-relief: bumps (~0.1 mm) break speculars into many small spots, on the wet zones; elsewhere the
    # surface is a smooth membrane with fine fibrous striation (the reference: "mostly smooth membranes with
    # fine fibrous striation, not bumpy everywhere; glints sit on the wet zones only")
    micro = fractal_noise(rng, (size, size), cell=1.5 * px, octaves=3)
    wet = np.clip(quantile_mask(value_noise(rng, (size, size), 6 * px), p.wetness, softness=0.5) + 0.5 * blood, 0, 1.5)
    fibres = _striation(rng, size, px) * (1.0 - fat) * (1.0 - vessels)
    albedo = albedo * (1.0 + 0.07 * fibres)[..., None]
    bump = 0.00008 * micro * (0.25 + 0.75 * np.clip(wet, 0.0, 1.0)) + 0.00002 * fibres
    bump += 0.00015 * fat * lobules  # fat lobules bulge and glisten
    gy, gx = np.gradient(bump, texel)
    return TissueMaps(half=map_half, texel=texel, albedo=np.clip(albedo, 0, 1).astype(np.float32),
                      wet=wet.astype(np.float32), bump_grad=np.stack([gx, gy], -1).astype(np.float32),
                      cavity=cavity)


def build_tissue(profile: TissueProfile, rng: np.random.Generator, half: float = 0.15, cell: float = 0.001,
                 map_half: float = 0.09, texel: float = 0.0001) -> Tissue:
    """A random tissue field for one procedure (deterministic given ``rng``'s state)."""
    n = round(2 * half / cell) + 1
    heights, organ = _heights(profile, rng, n, half)
    verts, tris, nrm = _grid_mesh(heights, half)
    maps = _maps(profile, rng, heights, organ, half, map_half, texel)
    return Tissue(half=half, cell=2 * half / (n - 1), heights=heights, vertices=verts, triangles=tris,
                  vertex_normals=nrm, maps=maps)
