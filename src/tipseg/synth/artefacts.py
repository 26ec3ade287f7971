"""The paper's hard scenarios as image and scene effects, each drawn at a profile's rate.

Scene effects (before the ray cast): a non-robotic laparoscopic instrument (metal, in the image,
not in the kinematics, not labelled). Tissue occlusion and close focus are motion events (see
:mod:`tipseg.synth.motion`). Image effects (on the linear image, before the sensor): blood on the
instruments, smoke, defocus blur from close focus, motion blur, glare from strong reflections.
All use OpenCV filters; only the per-pixel blends are written here.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from tipseg.geometry import PinholeCamera, Pose
from tipseg.synth.noise import fractal_noise
from tipseg.synth.scene import Hits, Surface


# --- scene: a non-robotic instrument ---------------------------------------------------------------------
def non_robotic_instrument(camera: PinholeCamera, camera_pose: Pose, tissue_height, rng: np.random.Generator
                           ) -> list[tuple[o3d.geometry.TriangleMesh, str]]:
    """A 5 mm laparoscopic grasper entering from an image edge towards the field.

    Returns ``(world mesh, material)`` pairs: an insulated (dark) shaft and two metal jaws.

    ``tissue_height``: callable (N, 2) -> (N,) surface heights, to keep the tool above the tissue.
    """
    # a point in view on the tissue, the tool's end 1-2 cm above it
    u = rng.uniform(0.25, 0.75) * camera.width
    v = rng.uniform(0.25, 0.75) * camera.height
    ray = camera.pixel_rays(camera_pose, np.array([[int(u), int(v)]]))[0]
    o, d = ray[:3].astype(np.float64), ray[3:].astype(np.float64)
    t = np.linspace(0.0, 0.4, 400)
    pts = o + t[:, None] * d
    below = np.flatnonzero(pts[:, 2] <= tissue_height(pts[:, :2]))
    hit = pts[below[0]] if len(below) else o + 0.08 * d
    end = hit + np.array([0.0, 0.0, rng.uniform(0.008, 0.02)])
    # it comes in from outside the view, from the side opposite the camera's image centre line
    cam_x = camera_pose.rotation.apply([1.0, 0.0, 0.0])
    cam_y = camera_pose.rotation.apply([0.0, 1.0, 0.0])
    side = rng.choice([-1.0, 1.0])
    direction = side * cam_x * rng.uniform(0.6, 1.0) + cam_y * rng.uniform(-0.6, 0.6) + np.array([0.0, 0.0, 0.25])
    direction /= np.linalg.norm(direction)
    length = 0.25
    shaft = o3d.geometry.TriangleMesh.create_cylinder(radius=0.0025, height=length, resolution=24, split=8)
    shaft.translate([0.0, 0.0, length / 2 + 0.006])  # along +z from just behind the jaws
    jaws = []
    opening = rng.uniform(0.0, 0.5)
    for s in (-1.0, 1.0):
        j = o3d.geometry.TriangleMesh.create_box(0.0012, 0.0035, 0.012)
        j.translate([-0.0006, -0.00175, -0.012])
        j.rotate(o3d.geometry.get_rotation_matrix_from_xyz([s * opening / 2, 0.0, 0.0]), center=[0, 0, 0])
        j.translate([0.0, 0.0, 0.006])
        jaws.append(j)
    # tool frame: z from the jaws back along the shaft (towards `direction`)
    z = direction
    x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    R = R @ o3d.geometry.get_rotation_matrix_from_xyz([0.0, 0.0, rng.uniform(0, np.pi)])
    out = []
    for m, material in [(shaft, "shaft"), *((j, "metal") for j in jaws)]:
        m.rotate(R, center=[0.0, 0.0, 0.0])
        m.translate(end)
        m.compute_vertex_normals()
        out.append((m, material))
    return out


# --- image effects ---------------------------------------------------------------------------------------
def blood_on_instruments(img: np.ndarray, hits: Hits, surfaces: list[Surface], arms: set[int],
                         rng: np.random.Generator, blood_rgb) -> np.ndarray:
    """Smears of blood on the wrist and jaws of ``arms``, fixed to the part (a 3-D pattern in its frame)."""
    flat = img.reshape(-1, 3)
    sid = hits.surface.reshape(-1)
    hit_idx = np.flatnonzero(hits.hit.reshape(-1))
    waves = rng.standard_normal((12, 3)) * 700.0  # random spatial frequencies (rad/m): blobs of a few mm
    phases = rng.uniform(0, 2 * np.pi, 12)
    cover = rng.uniform(0.25, 0.6)
    tint = np.asarray(blood_rgb, np.float32) * 1.6
    for k, s in enumerate(surfaces):
        if s.arm not in arms or s.label < 2 or s.part_pose is None:
            continue
        sel = np.flatnonzero(sid[hit_idx] == k)
        if not len(sel):
            continue
        local = s.part_pose.inverse().transform_points(hits.points[sel])
        field = np.sin(local @ waves.T + phases).sum(axis=1) / np.sqrt(6.0)  # ~unit std
        m = np.clip((field - (1 - 2 * cover)) * 2.0, 0.0, 1.0)[:, None].astype(np.float32)
        px = hit_idx[sel]
        flat[px] = flat[px] * (1 - m) + flat[px] * tint * m
    return img


def smoke(img: np.ndarray, rng: np.random.Generator, density: float) -> np.ndarray:
    """Diathermy smoke: a lit, patchy veil that lowers contrast and softens detail."""
    H, W = img.shape[:2]
    field = fractal_noise(rng, (H, W), cell=W / 3.0, octaves=3)
    a = (density * np.clip(0.55 + 0.45 * field, 0.0, 1.0))[..., None].astype(np.float32)
    level = float(np.mean(img)) * 1.6 + 0.15
    veil = np.array([0.92, 0.88, 0.86], np.float32) * level
    soft = cv2.GaussianBlur(img, (0, 0), W / 300.0)
    return (img * (1 - a) + soft * a * 0.5 + veil * a * 0.5).astype(np.float32)


def defocus(img: np.ndarray, depth: np.ndarray, focus_m: float, f_px: float, aperture_m: float = 0.0012
            ) -> np.ndarray:
    """Depth-dependent blur (thin lens): circle-of-confusion radius ``aperture f |1/z - 1/z_focus|`` px.

    Blurred copies at a few radii are blended per pixel (a layered approximation of a true lens blur).
    """
    z = np.where(np.isfinite(depth), depth, 1.0).astype(np.float32)
    coc = aperture_m * f_px * np.abs(1.0 / np.maximum(z, 1e-3) - 1.0 / focus_m)
    radii = [0.0, 1.5, 3.0, 6.0, 12.0, 24.0]
    coc = cv2.GaussianBlur(np.clip(coc, 0, radii[-1]), (0, 0), 3.0)  # no sharp seams at depth edges
    levels = [img] + [cv2.GaussianBlur(img, (0, 0), r / 2.0) for r in radii[1:]]
    out = img
    for i in range(1, len(radii)):  # between radii i-1 and i: blend those two levels
        w = np.clip((coc - radii[i - 1]) / (radii[i] - radii[i - 1]), 0.0, 1.0)[..., None]
        out = out * (1 - w) + levels[i] * w
    return out.astype(np.float32)


def motion_blur(img: np.ndarray, rng: np.random.Generator, length_px: float, mask: np.ndarray | None = None
                ) -> np.ndarray:
    """Linear motion blur of ``length_px`` in a random direction; only inside ``mask`` if given."""
    k = max(3, round(length_px) | 1)
    kernel = np.zeros((k, k), np.float32)
    a = rng.uniform(0, np.pi)
    c = (k - 1) / 2
    dx, dy = np.cos(a) * c, np.sin(a) * c
    cv2.line(kernel, (round(c - dx), round(c - dy)), (round(c + dx), round(c + dy)), 1.0, 1,
             cv2.LINE_AA)
    kernel /= kernel.sum()
    blurred = cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
    if mask is None:
        return blurred
    m = cv2.filter2D(mask.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)[..., None]
    return (img * (1 - m) + blurred * m).astype(np.float32)


def glare(img: np.ndarray, strength: float) -> np.ndarray:
    """Blooming around over-exposed highlights (light scattered in the optics)."""
    W = img.shape[1]
    over = np.clip(img - 0.9, 0.0, None)
    halo = cv2.GaussianBlur(over, (0, 0), W / 120.0) + 0.5 * cv2.GaussianBlur(over, (0, 0), W / 40.0)
    return img + strength * halo
