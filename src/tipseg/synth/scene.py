"""One frame's geometry in an Open3D raycasting scene, and the ray cast that gives image and labels.

The tissue mesh, the full-resolution posed instrument meshes and any non-robotic instrument go into
one :class:`open3d.t.geometry.RaycastingScene`; one cast per camera gives, per pixel, what is hit
first. The visible part labels and the arm map of a frame come from that same cast, so they are
exactly what the camera sees after occlusion (tissue in front of a jaw hides it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from tipseg.geometry import PinholeCamera, Pose

#: Surface kinds for shading.
TISSUE, SHAFT, METAL = 0, 1, 2
#: Label id of each part name (the contract: 0 bg, 1 base, 2 wrist, 3 tip).
PART_LABEL = {"base": 1, "wrist": 2, "tip": 3}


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

    @classmethod
    def from_legacy(cls, mesh: o3d.geometry.TriangleMesh, kind: int, label: int = 0, arm: int = -1,
                    part_pose: Pose | None = None) -> Surface:
        if not mesh.has_vertex_normals():
            mesh.compute_vertex_normals()
        return cls(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32),
                   np.asarray(mesh.vertex_normals, np.float32), kind, label, arm, part_pose)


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


@dataclass
class FrameScene:
    """The surfaces of one frame, cast against in one Open3D scene."""

    surfaces: list[Surface] = field(default_factory=list)
    _scene: o3d.t.geometry.RaycastingScene | None = None

    def add(self, s: Surface) -> None:
        self.surfaces.append(s)
        self._scene = None

    def _build(self) -> o3d.t.geometry.RaycastingScene:
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            for s in self.surfaces:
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

    def cast(self, camera: PinholeCamera, pose: Pose, directions: np.ndarray | None = None) -> Hits:
        """Cast one ray per pixel; ``directions``: the camera-frame (H*W, 3) ray directions (z = 1), if cached."""
        scene = self._build()
        if directions is None:
            directions = camera.pixel_rays().reshape(-1, 6)[:, 3:]
        origin = pose.position.astype(np.float32)
        d_all = directions @ pose.rotation.as_matrix().T.astype(np.float32)
        rays = np.empty((len(d_all), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = d_all
        res = scene.cast_rays(o3d.core.Tensor(rays))
        t = res["t_hit"].numpy()
        hit = np.isfinite(t)
        idx = np.flatnonzero(hit)
        g = res["geometry_ids"].numpy()[idx]
        prim = res["primitive_ids"].numpy()[idx]
        uv = res["primitive_uvs"].numpy()[idx]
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
        return Hits(H, W, hit.reshape(H, W), surf.reshape(H, W), depth, points.astype(np.float32),
                    normals.astype(np.float32), view.astype(np.float32), dist.astype(np.float32),
                    labels.reshape(H, W), arms.reshape(H, W))
