"""An instrument type: three part meshes (base, wrist, tip) in their part frames.

A part may consist of several pieces. Tip pieces can be *hinged*: the upper jaw (``hinge=+1``) and the
lower jaw (``hinge=-1``) turn by ``-/+ jaw/2`` about the tip frame's x axis (the yaw/hinge axis), so one
mesh per jaw serves every jaw opening and decimation is done once per mesh (cached per rate).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from tipseg.geometry import Pose
from tipseg.instruments.shapes import merge, rot_x

PARTS: tuple[str, ...] = ("base", "wrist", "tip")
#: label id of each part in every label map (the contract of DESIGN.md)
PART_LABELS: dict[str, int] = {"base": 1, "wrist": 2, "tip": 3}
MATERIALS = ("shaft", "metal", "dark")


@dataclass(frozen=True, eq=False)
class MeshPiece:
    """One rigid mesh of a part, in the part frame (metres)."""

    part: str
    mesh: o3d.geometry.TriangleMesh
    hinge: int = 0  # +1 upper jaw, -1 lower jaw, 0 rigid with the part frame
    material: str = "metal"

    def __post_init__(self):
        if self.part not in PARTS:
            raise ValueError(f"unknown part {self.part!r}")
        if self.hinge and self.part != "tip":
            raise ValueError("only tip pieces can be hinged")
        if self.material not in MATERIALS:
            raise ValueError(f"unknown material {self.material!r}; choose one of {MATERIALS}")

    def local_transform(self, jaw: float | None) -> np.ndarray:
        """Transform of the piece within its part frame for a jaw opening ``jaw`` (radians)."""
        if not self.hinge:
            return np.eye(4)
        opening = max(float(jaw if jaw is not None else DEFAULT_JAW), 0.0)  # closed jaws touch, no overlap
        return rot_x(-self.hinge * opening / 2)


#: jaw opening used when the kinematics carry none (radians)
DEFAULT_JAW = 0.35


@dataclass(eq=False)
class InstrumentModel:
    """An instrument type made of :class:`MeshPiece` s; see the module docstring."""

    name: str
    pieces: list[MeshPiece]
    description: str = ""
    _arrays: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        missing = [p for p in PARTS if not any(pc.part == p for pc in self.pieces)]
        if missing:
            raise ValueError(f"instrument {self.name!r} has no mesh for part(s) {missing}")

    # meshes ------------------------------------------------------------------------------------------
    def piece_arrays(self, decimation: float = 1.0) -> list[tuple[MeshPiece, np.ndarray, np.ndarray]]:
        """``(piece, vertices (N,3) float64, triangles (M,3) int32)`` per piece, decimated ``1/decimation``.

        Quadric decimation (Open3D ``simplify_quadric_decimation``) is run once per rate and cached.
        """
        key = round(float(decimation), 6)
        if key not in self._arrays:
            out = []
            for pc in self.pieces:
                mesh = decimate(pc.mesh, key)
                out.append((pc, np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()))
            self._arrays[key] = out
        return self._arrays[key]

    def triangle_count(self, decimation: float = 1.0) -> int:
        return sum(len(f) for _, _, f in self.piece_arrays(decimation))

    def part_mesh(self, part: str, jaw: float | None = 0.0, decimation: float = 1.0) -> o3d.geometry.TriangleMesh:
        """The whole ``part`` as one mesh in its part frame, jaws opened by ``jaw``."""
        meshes = []
        for pc, v, f in self.piece_arrays(decimation):
            if pc.part == part:
                meshes.append(_to_mesh(v, f, pc.local_transform(jaw)))
        return merge(meshes)

    def posed_pieces(self, part_poses: dict[str, Pose], jaw: float | None, decimation: float = 1.0
                     ) -> list[tuple[MeshPiece, np.ndarray, np.ndarray]]:
        """Every piece in the world frame: ``(piece, world vertices, triangles)``.

        ``x_world = T_world,part  T_part,piece(jaw)  x_piece``.
        """
        out = []
        for pc, v, f in self.piece_arrays(decimation):
            T = part_poses[pc.part].matrix @ pc.local_transform(jaw)
            out.append((pc, v @ T[:3, :3].T + T[:3, 3], f))
        return out

    def posed_meshes(self, part_poses: dict[str, Pose], jaw: float | None, decimation: float = 1.0
                     ) -> dict[str, o3d.geometry.TriangleMesh]:
        """One world-frame mesh per part (with normals), e.g. to add to a raycasting scene."""
        grouped: dict[str, list] = {p: [] for p in PARTS}
        for pc, v, f in self.posed_pieces(part_poses, jaw, decimation):
            grouped[pc.part].append(_to_mesh(v, f))
        return {p: merge(ms) for p, ms in grouped.items()}


def _to_mesh(v: np.ndarray, f: np.ndarray, T: np.ndarray | None = None) -> o3d.geometry.TriangleMesh:
    if T is not None:
        v = v @ T[:3, :3].T + T[:3, 3]
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    return m


def decimate(mesh: o3d.geometry.TriangleMesh, rate: float) -> o3d.geometry.TriangleMesh:
    """Quadric decimation to ``1/rate`` of the triangles (at least 12); rate 1 returns the mesh itself."""
    n = len(mesh.triangles)
    if rate <= 1.0 or n <= 12:
        return mesh
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=max(12, int(round(n / rate))))
    out.remove_unreferenced_vertices()
    return out
