"""Image formation: endoscope headlight, wet tissue, metal, vignetting, sensor noise and JPEG.

The endoscope carries its light next to the lens, so light and view directions coincide (a
"headlight"): diffuse shading is ``n . v``, Blinn-Phong speculars peak where the surface faces the
lens (``(n . v)^shininess``), and irradiance falls off with the squared distance. Per-frame auto
exposure normalises by the median scene distance, as an endoscope camera does; instruments closer
than the tissue come out brighter. The shading model is a few lines of numpy (no renderer does it
for a ray cast), the sensor stage uses OpenCV for the JPEG round trip.
"""

from __future__ import annotations

import cv2
import numpy as np

from tipseg.synth.profiles import ProcedureProfile
from tipseg.synth.scene import METAL, SHAFT, TISSUE, Hits, Surface
from tipseg.synth.tissue import TissueMaps

#: Materials of the robot instruments (display-space albedo, specular lobes (weight, exponent)).
METAL_ALBEDO = np.array([0.27, 0.27, 0.28], np.float32)
SHAFT_ALBEDO = np.array([0.045, 0.045, 0.05], np.float32)
METAL_LOBES = ((0.30, 10.0), (1.5, 60.0), (2.4, 500.0))  # worn steel: duller than polished chrome
SHAFT_LOBES = ((0.10, 8.0), (0.5, 40.0), (1.2, 400.0))  # satin


def _lobes(ndv: np.ndarray, lobes) -> np.ndarray:
    return sum(w * ndv**e for w, e in lobes)


def _bumped(normals: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Normals of the height field ``z = h + b`` from those of ``z = h`` and ``grad b`` (exact)."""
    nz = np.maximum(normals[:, 2:3], 1e-3)
    n = normals / nz
    n[:, :2] -= grad
    return n / np.linalg.norm(n, axis=1, keepdims=True)


#: Worn-metal pattern: a few plane waves in the part's own frame (wavelengths in metres), the same on every
#: frame for one instrument (phases from its arm and part), so wear stays put on the metal as it moves.
_WEAR_WAVES = np.array([[0.61, 0.35, 0.71, 0.0031], [-0.42, 0.88, 0.22, 0.0019], [0.17, -0.53, 0.83, 0.0047],
                        [0.90, 0.10, -0.42, 0.0013]], np.float32)


def _part_frame_texture(points: np.ndarray, surfaces: list[Surface], sid: np.ndarray, texture) -> np.ndarray:
    """Per hit point, ``texture(surface, local points)`` of its surface in that part's own frame (so a pattern
    stays put on the part as it moves); 1 where a surface has no part pose."""
    out = np.ones(len(points), np.float32)
    for k in np.unique(sid):
        s = surfaces[k]
        if s.part_pose is None:
            continue
        sel = sid == k
        out[sel] = texture(s, s.part_pose.inverse().transform_points(points[sel]).astype(np.float32))
    return out


def _metal(s: Surface, local: np.ndarray) -> np.ndarray:
    phase = 1.7 * (s.arm + 1) + 0.9 * s.label
    grooves = 0.5 + 0.5 * np.sin(2 * np.pi * local[:, 2] / 0.0006 + phase)  # ~0.6 mm pitch
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * np.hypot(local[:, 0], local[:, 1]) / 0.0011)
    wear = sum(np.sin(2 * np.pi * (local @ w[:3]) / w[3] + phase * (j + 1)) for j, w in enumerate(_WEAR_WAVES))
    wear = np.clip(wear / 2.0, -1.0, 1.0)  # in [-1, 1], smooth blotches of a few millimetres
    f = 0.86 + 0.06 * grooves + 0.04 * rings + 0.12 * wear
    if s.label == 3:  # serrated jaws
        teeth = 0.5 + 0.5 * np.sin(2 * np.pi * local[:, 2] / 0.0007)
        f = f * (0.75 + 0.35 * teeth ** 2)
    return f


def _metal_texture(points: np.ndarray, surfaces: list[Surface], sid: np.ndarray) -> np.ndarray:
    """Albedo factor of the metal parts, in the part's own frame: fine machining grooves along the part, rings
    round it, worn and dulled patches (real instruments are scratched grey steel, not chrome), and on the
    jaws the serration across their grasping faces (0.7 mm pitch, strong), which reads as fine stripes."""
    return _part_frame_texture(points, surfaces, sid, _metal)


def _shaft(s: Surface, local: np.ndarray) -> np.ndarray:
    theta, z = np.arctan2(local[:, 1], local[:, 0]), local[:, 2]
    phase = 2.3 * (s.arm + 1)
    streaks = np.sin(97 * theta + 3.1 * np.sin(2 * np.pi * z / 0.0131 + phase)) * \
        np.sin(2 * np.pi * z / 0.0023 + 41 * theta + phase)
    mottle = np.sin(2 * np.pi * z / 0.0071 + 5 * theta + phase) + np.sin(13 * theta - 2 * np.pi * z / 0.0043)
    return 0.82 + 0.16 * streaks + 0.07 * mottle


def _shaft_texture(points: np.ndarray, surfaces: list[Surface], sid: np.ndarray) -> np.ndarray:
    """Albedo factor of the shafts, in the part's own frame: the fibre-wound or bead-blasted finish of a real
    shaft, fine streaks along it mottled every few millimetres (the reference's shafts are textured grey or
    dark, not a uniform paint)."""
    return _part_frame_texture(points, surfaces, sid, _shaft)


def shade(hits: Hits, surfaces: list[Surface], maps: TissueMaps, profile: ProcedureProfile,
          env_rgb: np.ndarray | None = None, exposure_distance: float | None = None,
          shaft_grey: np.ndarray | None = None) -> np.ndarray:
    """The linear display image (H, W, 3) float32 in [0, ~3] before vignetting and sensor.

    ``env_rgb``: the colour reflected by metal (the surrounding tissue; default the profile's base).
    ``exposure_distance``: distance the auto exposure normalises to (default: the median hit).
    ``shaft_grey``: per arm, the albedo of its shaft's finish (default :data:`SHAFT_ALBEDO` for every arm;
    unlabelled non-robotic shafts keep it).
    """
    light, tis_p = profile.lighting, profile.tissue
    H, W = hits.height, hits.width
    img = np.zeros((H * W, 3), np.float32)
    if not len(hits.points):
        return img.reshape(H, W, 3)
    sid = hits.surface.reshape(-1)[hits.hit.reshape(-1)]
    kinds = np.array([s.kind for s in surfaces], np.int8)[sid]
    d_ref = float(np.median(hits.distance)) if exposure_distance is None else exposure_distance
    E = (d_ref / np.maximum(hits.distance, 1e-3)) ** 2  # headlight fall-off, auto-exposed
    E = np.minimum(E, 3.0) * light.exposure
    normals = hits.normals
    out = np.zeros((len(sid), 3), np.float32)
    env = np.asarray(tis_p.base_rgb if env_rgb is None else env_rgb, np.float32)

    t = np.flatnonzero(kinds == TISSUE)
    if len(t):
        smp = maps.sample(hits.points[t, :2])
        n = _bumped(normals[t], smp["bump_grad"])
        ndv = np.clip(np.einsum("ij,ij->i", n, hits.view[t]), 0.0, 1.0)
        wrap = (ndv + 0.4) / 1.4  # light scattered under the surface softens the terminator
        diffuse = smp["albedo"] * (light.ambient + (1 - light.ambient) * E[t] * wrap)[:, None] * smp["cavity"][:, None]
        spec = E[t] * tis_p.gloss * (smp["wet"] * ndv**tis_p.shininess + 0.04 * ndv**8)
        out[t] = diffuse + 2.2 * spec[:, None]

    for kind, albedo, lobes, env_w in ((METAL, METAL_ALBEDO, METAL_LOBES, 0.6), (SHAFT, SHAFT_ALBEDO, SHAFT_LOBES, 0.06)):
        m = np.flatnonzero(kinds == kind)
        if not len(m):
            continue
        ndv = np.clip(np.einsum("ij,ij->i", normals[m], hits.view[m]), 0.0, 1.0)
        if kind == METAL:
            a = albedo[None, :] * _metal_texture(hits.points[m], surfaces, sid[m])[:, None]
        else:
            a = np.broadcast_to(albedo, (len(m), 3))
            if shaft_grey is not None:
                arm = np.array([s.arm for s in surfaces], np.int64)[sid[m]]
                grey = np.where(arm >= 0, np.asarray(shaft_grey, np.float32)[np.maximum(arm, 0)], albedo[0])
                a = (albedo / albedo[0])[None, :] * grey[:, None]
            a = a * _shaft_texture(hits.points[m], surfaces, sid[m])[:, None]
        diffuse = a * (light.ambient + E[m] * ndv)[:, None]
        # metal mirrors the pink surroundings at grazing angles, the light itself near the normal
        reflect = env[None, :] * (env_w * E[m] * (1 - ndv) ** 2)[:, None]
        out[m] = diffuse + reflect + (E[m] * _lobes(ndv, lobes))[:, None]

    out *= np.asarray(light.white_balance, np.float32)
    if len(out) == H * W:
        return out.reshape(H, W, 3)
    img[hits.hit.reshape(-1)] = out
    return img.reshape(H, W, 3)


def vignette(img: np.ndarray, strength: float) -> np.ndarray:
    """Darken towards the corners: factor ``1 - strength`` at the corners, 1 at the centre."""
    H, W = img.shape[:2]
    y, x = np.ogrid[0:H, 0:W]
    r2 = ((x + 0.5 - W / 2) / (W / 2)) ** 2 + ((y + 0.5 - H / 2) / (H / 2)) ** 2
    f = 1.0 - strength * np.clip(r2 / 2.0, 0, 1) ** 1.3
    return img * f[..., None].astype(np.float32)


#: Camera response: linear up to KNEE, then a shoulder that rolls off towards WHITE (an endoscope's
#: processor compresses highlights: the reference frame has no clipped pixel, its 99.9th percentile of
#: brightness is 248 of 255). WHITE = 0.96 (245) rather than 0.973: the JPEG round trip rings a few levels
#: above it at the edges of highlights.
KNEE, WHITE = 0.72, 0.96


def tone(img: np.ndarray) -> np.ndarray:
    """Linear up to :data:`KNEE`, then ``KNEE + (WHITE - KNEE)(1 - exp(-(x - KNEE) / (WHITE - KNEE)))``:
    continuous with slope 1 at the knee, approaching ``WHITE`` without reaching it (no clipped highlights)."""
    span = WHITE - KNEE
    over = np.maximum(img - KNEE, 0.0)
    return np.where(img > KNEE, KNEE + span * (1 - np.exp(-over / span)), img)


def sharpen(img: np.ndarray, amount: float) -> np.ndarray:
    """The camera processor's edge enhancement: an unsharp mask ``x + amount (x - G_sigma * x)`` with sigma
    1 px per 640 px of width (endoscope processors sharpen; it raises the noise with the detail)."""
    if amount <= 0:
        return img
    sigma = img.shape[1] / 640.0
    return img + amount * (img - cv2.GaussianBlur(img, (0, 0), sigma))


def sensor(img: np.ndarray, noise_std: float, jpeg_quality: int, rng: np.random.Generator,
           sharpening: float = 0.0) -> np.ndarray:
    """Signal-dependent sensor noise, the processor's edge enhancement, its tone curve (last, so that a
    sharpened highlight rolls off too), 8-bit quantisation and a JPEG round trip -> uint8 RGB."""
    x = np.clip(img, 0.0, None)
    if noise_std > 0:
        sigma = noise_std * np.sqrt(0.25 + np.minimum(x, 1.0))
        x = x + sigma * rng.standard_normal(x.shape, dtype=np.float32)
    x = tone(np.clip(sharpen(x, sharpening), 0.0, None))
    u8 = np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
    _, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
