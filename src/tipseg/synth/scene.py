"""One frame's geometry in an Open3D raycasting scene, and the ray cast that gives image and labels.

The tissue mesh, the full-resolution posed instrument meshes and any non-robotic instrument go into
one :class:`open3d.t.geometry.RaycastingScene`; one cast per camera gives, per pixel, what is hit
first. The visible part labels and the arm map of a frame come from that same cast, so they are
exactly what the camera sees after occlusion (tissue in front of a jaw hides it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import open3d as o3d

from tipseg.geometry import PinholeCamera, Pose
from tipseg.render import fill_projected_hull

#: Surface kinds for shading.
TISSUE, SHAFT, METAL = 0, 1, 2


@dataclass
class Surface:
    """One mesh in the scene and what it is."""

    vertices: np.ndarray  # (n, 3) float32, world
    triangles: np.ndarray  # (m, 3) uint32
    normals: np.ndarray  # (n, 3) float32 vertex normals, world
    kind: int  # TISSUE, SHAFT or METAL
    label: int = 0  # part label (0 for tissue and non-robotic instruments)
    arm: int = -1  # arm index, -1 if not a robot instrument
    part_pose: Pose | None = None  # the part's pose (for part-frame texture), if any


@dataclass
class Hits:
    """Per-pixel result of one cast, for an (H, W) image; arrays of the hit pixels are flat (N,)."""

    height: int
    width: int
    hit: np.ndarray  # (H, W) bool
    surface: np.ndarray  # (H, W) int32 index into the scene's surfaces, -1 = nothing
    depth: np.ndarray  # (H, W) float32 camera z (inf where nothing)
    points: np.ndarray  # (N, 3) world hit points of the hit pixels (row-major order)
    normals: np.ndarray  # (N, 3) unit, facing the camera
    view: np.ndarray  # (N, 3) unit vectors from the hit point to the camera
    distance: np.ndarray  # (N,) metres from the camera centre
    labels: np.ndarray  # (H, W) uint8 visible part labels
    arms: np.ndarray  # (H, W) int16 arm index, -1 none


class StaticScene:
    """A surface that stays put for many frames (the tissue), in its own scene: its BVH is built once."""

    def __init__(self, surface: Surface):
        self.surface = surface
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(surface.vertices), o3d.core.Tensor(surface.triangles))


@dataclass
class FrameScene:
    """The surfaces of one frame: an optional static one (index 0) plus per-frame ones (in one scene).

    A cast goes against both scenes and keeps the nearer hit per ray, which is what one scene holding
    everything would give, without rebuilding the static surface's BVH every frame.
    """

    static: StaticScene | None = None
    surfaces: list[Surface] = field(default_factory=list)
    _scene: o3d.t.geometry.RaycastingScene | None = None

    def __post_init__(self):
        if self.static is not None and not self.surfaces:
            self.surfaces.append(self.static.surface)

    def add(self, s: Surface) -> None:
        self.surfaces.append(s)
        self._scene = None

    @property
    def _first_dynamic(self) -> int:
        return 0 if self.static is None else 1

    def _build(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            for s in self.surfaces[self._first_dynamic:]:
                scene.add_triangles(o3d.core.Tensor(s.vertices), o3d.core.Tensor(s.triangles))  # ids 0, 1, ...
            self._scene = scene
            # all surfaces' triangles (as indices into all their normals) for one vectorised gather
            n_vert = np.cumsum([0] + [len(s.normals) for s in self.surfaces])
            self._tri_base = np.cumsum([0] + [len(s.triangles) for s in self.surfaces])
            self._all_tris = np.concatenate([s.triangles + np.uint32(o) for s, o in zip(self.surfaces, n_vert)])
            self._all_normals = np.concatenate([s.normals for s in self.surfaces])
            self._label_of = np.array([s.label for s in self.surfaces], np.uint8)
            self._arm_of = np.array([s.arm for s in self.surfaces], np.int16)
        return self._scene

    def _dynamic_pixels(self, camera: PinholeCamera, pose: Pose) -> np.ndarray | None:
        """Flat indices of the pixels the per-frame surfaces can cover (their projected convex hulls,
        dilated by 2 px), or None for all pixels (a surface reaching behind the camera)."""
        H, W = camera.height, camera.width
        mask = np.zeros((H, W), np.uint8)
        to_cam = pose.inverse()
        for s in self.surfaces[self._first_dynamic:]:
            p = to_cam.transform_points(s.vertices)
            if np.any(p[:, 2] <= 1e-3):
                return None
            fill_projected_hull(mask, camera, p, s.triangles)
        mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))
        return np.flatnonzero(mask.reshape(-1))

    def _cast_all(self, rays: np.ndarray, dynamic_pixels: np.ndarray | None):
        """(t, surface index, primitive id, uv) of the nearest hit over both scenes."""
        n = len(rays)
        dynamic = self._build()
        first = self._first_dynamic
        res = None
        if len(self.surfaces) > first:
            sub = rays if dynamic_pixels is None else rays[dynamic_pixels]
            res = dynamic.cast_rays(o3d.core.Tensor(sub))
            t = np.full(n, np.inf, np.float32)
            g = np.zeros(n, np.int64)
            prim = np.zeros(n, np.int64)
            uv = np.zeros((n, 2), np.float32)
            at = slice(None) if dynamic_pixels is None else dynamic_pixels
            t[at] = res["t_hit"].numpy()
            g[at] = res["geometry_ids"].numpy().astype(np.int64) + first
            prim[at] = res["primitive_ids"].numpy()
            uv[at] = res["primitive_uvs"].numpy()
        tensor = o3d.core.Tensor(rays)
        if self.static is None:
            if res is None:  # nothing to hit
                return np.full(n, np.inf, np.float32), np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros((n, 2), np.float32)
            return t, g, prim, uv
        st = self.static.scene.cast_rays(tensor)
        t_s = st["t_hit"].numpy()
        if res is None:
            return t_s, np.zeros(len(t_s), np.int64), st["primitive_ids"].numpy().astype(np.int64), \
                st["primitive_uvs"].numpy()
        nearer = t_s < t
        t = np.where(nearer, t_s, t)
        g = np.where(nearer, 0, g)
        prim = np.where(nearer, st["primitive_ids"].numpy().astype(np.int64), prim)
        uv = np.where(nearer[:, None], st["primitive_uvs"].numpy(), uv)
        return t, g, prim, uv

    def cast(self, camera: PinholeCamera, pose: Pose, directions: np.ndarray | None = None) -> Hits:
        """Cast one ray per pixel; ``directions``: the camera-frame (H*W, 3) ray directions (z = 1), if cached."""
        self._build()
        if directions is None:
            directions = camera.pixel_rays().reshape(-1, 6)[:, 3:]
        origin = pose.position.astype(np.float32)
        rays = np.empty((len(directions), 6), np.float32)
        rays[:, :3] = origin
        # rotate the directions into the world (OpenCV's transform: numpy's (N, 3) @ (3, 3) is slow here)
        d_all = cv2.transform(directions.reshape(-1, 1, 3), pose.rotation.as_matrix().astype(np.float32)).reshape(-1, 3)
        rays[:, 3:] = d_all
        t_all, g_all, prim_all, uv_all = self._cast_all(rays, self._dynamic_pixels(camera, pose))
        hit = np.isfinite(t_all)
        t = t_all
        idx = slice(None) if hit.all() else np.flatnonzero(hit)  # usually every ray hits the tissue: no copies
        g, prim, uv = g_all[idx], prim_all[idx], uv_all[idx]
        d = d_all[idx]
        th = t[idx]
        points = origin + d * th[:, None]
        # smooth normals: barycentric interpolation of vertex normals (Open3D gives face normals only)
        tri = self._all_tris[self._tri_base[g] + prim]
        nrm = self._all_normals
        w1, w2 = uv[:, 0:1], uv[:, 1:2]
        normals = (1 - w1 - w2) * nrm[tri[:, 0]] + w1 * nrm[tri[:, 1]] + w2 * nrm[tri[:, 2]]
        normals /= np.maximum(np.sqrt(np.einsum("ij,ij->i", normals, normals)), 1e-9)[:, None]
        dnorm = np.sqrt(np.einsum("ij,ij->i", d, d))
        dist = dnorm * th
        view = -d / dnorm[:, None]
        flip = np.einsum("ij,ij->i", normals, view) < 0  # back faces of thin parts: face the camera
        normals[flip] *= -1
        H, W = camera.height, camera.width
        surf = np.full(t.shape, -1, np.int32)
        surf[idx] = g
        labels = np.zeros(t.shape, np.uint8)
        arms = np.full(t.shape, -1, np.int16)
        labels[idx] = self._label_of[g]
        arms[idx] = self._arm_of[g]
        depth = np.where(hit, t, np.inf).astype(np.float32).reshape(H, W)
        f32 = {"dtype": np.float32, "copy": False}
        return Hits(H, W, hit.reshape(H, W), surf.reshape(H, W), depth, points.astype(**f32),
                    normals.astype(**f32), view.astype(**f32), dist.astype(**f32), labels.reshape(H, W),
                    arms.reshape(H, W))
