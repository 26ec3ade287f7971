"""One synthetic frame: pose the scene at time ``t``, cast it for each eye, shade, add the effects.

The labels and the arm map come from the left eye's ray cast of the true scene (what the camera
sees after occlusion); the image effects change pixels, never labels, as in a real annotated frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from tipseg.geometry import PinholeCamera, Pose
from tipseg.instruments import InstrumentModel
from tipseg.parts import PART_IDS
from tipseg.synth import artefacts
from tipseg.synth.motion import MotionPlan
from tipseg.synth.profiles import ProcedureProfile
from tipseg.synth.scene import METAL, SHAFT, TISSUE, FrameScene, Hits, StaticScene, Surface
from tipseg.synth.shading import sensor, shade, vignette
from tipseg.synth.tissue import Tissue

#: Shading kind of each instrument material (see tipseg.instruments.model.MATERIALS).
MATERIAL_KIND = {"shaft": SHAFT, "metal": METAL, "dark": SHAFT}


@dataclass(frozen=True)
class FrameEffects:
    """The hard scenarios drawn for one frame slot (motion events live in the motion plan)."""

    smoke: float = 0.0  # density, 0 = none
    non_robotic: bool = False
    blood_arms: frozenset[int] = field(default_factory=frozenset)
    reflections: float = 0.0  # glare strength, 0 = none
    motion_blur: float = 0.0  # length as a share of the image width, 0 = none
    motion_blur_instruments_only: bool = True


def draw_effects(rates, n_arms: int, rng: np.random.Generator) -> FrameEffects:
    """Draw one slot's effects; always consumes the same number of random numbers."""
    u = rng.random(6)
    extra = rng.random(6)
    return FrameEffects(
        smoke=float(0.25 + 0.45 * extra[0]) if u[0] < rates.smoke else 0.0,
        non_robotic=bool(u[1] < rates.non_robotic),
        blood_arms=frozenset(i for i in range(n_arms) if u[2] < rates.blood_on_instruments and
                             (i == int(extra[1] * n_arms) or extra[2] < 0.3)),
        reflections=float(0.6 + 0.8 * extra[3]) if u[3] < rates.reflections else 0.0,
        motion_blur=float(0.006 + 0.02 * extra[4]) if u[4] < rates.motion_blur else 0.0,
        motion_blur_instruments_only=bool(extra[5] < 0.6),
    )


@dataclass
class FrameImages:
    left: np.ndarray  # (H, W, 3) uint8
    right: np.ndarray | None
    labels: np.ndarray  # (H, W) uint8 visible parts of the left image
    arms: np.ndarray  # (H, W) int16 arm index, -1 none


def _arrays(mesh: o3d.geometry.TriangleMesh):
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32), \
        np.asarray(mesh.vertex_normals, np.float32)


def _merge(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]):
    """Concatenate (vertices, triangles, normals) triples into one."""
    offsets = np.cumsum([0] + [len(v) for v, _, _ in parts[:-1]])
    return (np.concatenate([v for v, _, _ in parts]), np.concatenate([f + o for (_, f, _), o in zip(parts, offsets)]),
            np.concatenate([n for _, _, n in parts]))


def instrument_surfaces(model: InstrumentModel, part_poses: dict[str, Pose], jaw: float, arm: int) -> list[Surface]:
    """The full-resolution posed pieces of one instrument, one surface per (part, material kind)."""
    groups: dict[tuple[str, int], list] = {}
    for piece, verts, tris in model.posed_pieces(part_poses, jaw):
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))
        groups.setdefault((piece.part, MATERIAL_KIND[piece.material]), []).append(_arrays(m))
    out = []
    for (part, kind), parts in groups.items():
        v, f, n = _merge(parts)
        out.append(Surface(v, f.astype(np.uint32), n, kind, PART_IDS[part], arm, part_poses[part]))
    return out


class FrameRenderer:
    """Renders frames of one procedure (tissue, instruments, cameras fixed; motion from the plan)."""

    def __init__(self, profile: ProcedureProfile, tissue: Tissue, plan: MotionPlan,
                 models: dict[str, InstrumentModel], camera: PinholeCamera, T_left_right: Pose | None,
                 shaft_grey: np.ndarray | None = None):
        self.profile, self.tissue, self.plan, self.models = profile, tissue, plan, models
        self.shaft_grey = shaft_grey  # per arm, the albedo of its shaft (shading.shade)
        self.camera, self.T_left_right = camera, T_left_right
        self._tissue = StaticScene(Surface(tissue.vertices, tissue.triangles, tissue.vertex_normals, TISSUE))
        self._directions = camera.pixel_rays().reshape(-1, 6)[:, 3:].copy()  # camera frame, cached

    def scene(self, t: float, effects: FrameEffects, rng: np.random.Generator) -> tuple[FrameScene, Pose]:
        scene = FrameScene(self._tissue)
        for i, arm in enumerate(self.plan.arms):
            poses, jaw = self.plan.part_poses(i, t)
            for s in instrument_surfaces(self.models[arm.instrument_type], poses, jaw, i):
                scene.add(s)
        cam_pose = self.plan.camera_pose(t)
        if effects.non_robotic:
            for m, material in artefacts.non_robotic_instrument(self.camera, cam_pose, self.tissue.height_at, rng):
                scene.add(Surface(*_arrays(m), MATERIAL_KIND[material]))  # label 0, arm -1: not labelled
        return scene, cam_pose

    def _image(self, hits: Hits, scene: FrameScene, t: float, effects: FrameEffects, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)  # the same effect draws for both eyes
        p = self.profile
        img = shade(hits, scene.surfaces, self.tissue.maps, p, shaft_grey=self.shaft_grey)
        if effects.blood_arms:
            img = artefacts.blood_on_instruments(img, hits, scene.surfaces, set(effects.blood_arms), rng,
                                                 p.tissue.blood_rgb)
        if effects.smoke:
            img = artefacts.smoke(img, rng, effects.smoke)
        close = self.plan.close_focus(t)
        if close > 0.05:
            focus = float(self.plan.camera.distance(t))  # the endoscope stays focused at its working distance
            img = artefacts.defocus(img, hits.depth, focus, self.camera.fx, aperture_m=0.0008 * close)
        if effects.motion_blur:
            mask = (hits.arms >= 0) if effects.motion_blur_instruments_only else None
            img = artefacts.motion_blur(img, rng, effects.motion_blur * self.camera.width, mask)
        if effects.reflections:
            img = artefacts.glare(img, effects.reflections)
        img = vignette(img, p.lighting.vignetting)
        return sensor(img, p.lighting.noise_std, p.lighting.jpeg_quality, rng, p.lighting.sharpening)

    def render(self, t: float, effects: FrameEffects, rng: np.random.Generator, stereo: bool) -> FrameImages | None:
        """The frame at ``t``, or None when no instrument part is visible in the left image."""
        scene, pose = self.scene(t, effects, rng)
        seed = int(rng.integers(0, 2**63 - 1))
        hits = scene.cast(self.camera, pose, self._directions)
        if not (hits.labels > 0).any():
            return None
        left = self._image(hits, scene, t, effects, seed)
        right = None
        if stereo:
            hits_r = scene.cast(self.camera, pose @ self.T_left_right, self._directions)
            right = self._image(hits_r, scene, t, effects, seed)
        return FrameImages(left, right, hits.labels, hits.arms)
