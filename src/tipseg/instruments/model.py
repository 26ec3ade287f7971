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
from tipseg.overlap import iou
from tipseg.parts import PARTS

MATERIALS = ("shaft", "metal", "dark")
#: jaw opening used when the kinematics carry none (radians)
DEFAULT_JAW = 0.35


def logged_jaw(jaw: float | None) -> float:
    """The jaw opening the kinematics stand for (radians): the logged one, or :data:`DEFAULT_JAW` if none."""
    return float(jaw if jaw is not None else DEFAULT_JAW)


def hinge_opening(jaw: float | None) -> float:
    """The opening the jaws are drawn at: closed jaws (a negative opening, grip force) touch, no overlap."""
    return max(logged_jaw(jaw), 0.0)


@dataclass(frozen=True, eq=False)
class MeshPiece:
    """One rigid mesh of a part, in the part frame (metres)."""

    part: str
    mesh: o3d.geometry.TriangleMesh
    hinge: int = 0  # +1 upper jaw, -1 lower jaw, 0 rigid with the part frame
    material: str = "metal"
    #: the part frame that poses this piece, when it is not its label's: the dVRK roll link carries the
    #: proximal clevis (posed by base) that EndoVis labels wrist
    frame: str | None = None

    def __post_init__(self):
        if self.part not in PARTS:
            raise ValueError(f"unknown part {self.part!r}")
        if self.frame is not None and self.frame not in PARTS:
            raise ValueError(f"unknown frame {self.frame!r}; choose one of {PARTS}")
        if self.hinge and self.frame not in (None, "tip"):
            raise ValueError("a hinged jaw is posed by the tip frame")
        if self.hinge and self.part != "tip":
            raise ValueError("only tip pieces can be hinged")
        if self.material not in MATERIALS:
            raise ValueError(f"unknown material {self.material!r}; choose one of {MATERIALS}")

    def local_transform(self, jaw: float | None) -> np.ndarray:
        """Transform of the piece within its part frame for a jaw opening ``jaw`` (radians)."""
        if not self.hinge:
            return np.eye(4)
        return rot_x(-self.hinge * hinge_opening(jaw) / 2)


@dataclass(eq=False)
class InstrumentModel:
    """An instrument type made of :class:`MeshPiece` s; see the module docstring."""

    name: str
    pieces: list[MeshPiece]
    description: str = ""
    #: check each piece's decimation against the full mesh and lower it where it is not faithful (user CAD;
    #: the built-in pieces are convex, and exact under decimation by construction)
    check_decimation: bool = False
    #: what the check decided, one line per lowered piece (also sent to ``warnings``)
    decimation_notes: list[str] = field(default_factory=list)
    _arrays: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        missing = [p for p in PARTS if not any(pc.part == p for pc in self.pieces)]
        if missing:
            raise ValueError(f"instrument {self.name!r} has no mesh for part(s) {missing}")

    @property
    def hinged_jaws(self) -> bool:
        """Whether the tip opens: some tip piece turns about the hinge with the jaw angle."""
        return any(pc.hinge for pc in self.pieces if pc.part == "tip")

    # meshes ------------------------------------------------------------------------------------------
    def _faithful_rate(self, k: int, pc: MeshPiece, rate: float) -> float:
        """The largest of rate, rate/2, ..., 1 whose decimated silhouettes keep DECIMATION_TOLERANCE IoU."""
        tried = []
        r = rate
        while r > 1.0:
            iou = decimation_fidelity(pc.mesh, r)
            tried.append(f"{r:g}: {iou:.3f}")
            if iou >= DECIMATION_TOLERANCE:
                break
            r = max(1.0, r / 2) if r / 2 >= 1.5 else 1.0
        if r != rate:
            import warnings

            note = (f"instrument {self.name}, piece {k} ({pc.part}): decimation {rate:g} is not faithful (worst-view "
                    f"silhouette IoU {', '.join(tried)} against the full mesh, tolerance {DECIMATION_TOLERANCE}); "
                    f"using {r:g}")
            self.decimation_notes.append(note)
            warnings.warn(note, stacklevel=2)
        return r

    def piece_arrays(self, decimation: float = 1.0) -> list[tuple[MeshPiece, np.ndarray, np.ndarray]]:
        """``(piece, vertices (N,3) float64, triangles (M,3) int32)`` per piece, decimated ``1/decimation``.

        Quadric decimation (Open3D ``simplify_quadric_decimation``) is run once per rate and cached.
        """
        key = round(float(decimation), 6)
        if key not in self._arrays:
            out = []
            for k, pc in enumerate(self.pieces):
                rate = self._faithful_rate(k, pc, key) if self.check_decimation else key
                mesh = decimate(pc.mesh, rate)
                if mesh is not pc.mesh and is_convex(np.asarray(pc.mesh.vertices), np.asarray(pc.mesh.triangles)):
                    mesh = mesh.compute_convex_hull()[0]  # keep convex pieces convex (the renderer relies on it)
                out.append((pc, np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()))
            self._arrays[key] = out
        return self._arrays[key]

    def piece_transforms(self, part_poses: dict[str, Pose], jaw: float | None, decimation: float = 1.0
                         ) -> list[tuple[MeshPiece, np.ndarray, np.ndarray, np.ndarray]]:
        """``(piece, local vertices, triangles, T_world,piece (4x4))`` for every piece."""
        part_matrix = {part: pose.matrix for part, pose in part_poses.items()}
        return [(pc, v, f, part_matrix[pc.frame or pc.part] @ pc.local_transform(jaw) if pc.hinge
                 else part_matrix[pc.frame or pc.part])
                for pc, v, f in self.piece_arrays(decimation)]

    def convex_pieces(self, decimation: float = 1.0) -> list[bool]:
        """Whether each (decimated) piece is a convex polytope, in :meth:`piece_arrays` order (cached)."""
        key = ("convex", round(float(decimation), 6))
        if key not in self._arrays:
            self._arrays[key] = [is_convex(v, f) for _, v, f in self.piece_arrays(decimation)]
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
        return [(pc, v @ T[:3, :3].T + T[:3, 3], f) for pc, v, f, T in self.piece_transforms(part_poses, jaw, decimation)]


def _to_mesh(v: np.ndarray, f: np.ndarray, T: np.ndarray | None = None) -> o3d.geometry.TriangleMesh:
    if T is not None:
        v = v @ T[:3, :3].T + T[:3, 3]
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.compute_vertex_normals()
    return m


def is_convex(vertices: np.ndarray, triangles: np.ndarray, rel_tol: float = 1e-3) -> bool:
    """True if every vertex lies behind (or on) the plane of every face: the mesh bounds a convex body.

    Face normals are oriented away from the vertex centroid, so the test needs no consistent winding.
    ``rel_tol`` (of the mesh size) forgives the slight folds of non-planar quads (10 um on a 10 mm jaw).
    """
    if len(triangles) < 4:
        return False
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-12 * max(1.0, float(norm.max()))
    n, a = n[keep] / norm[keep, None], a[keep]
    centre = vertices.mean(axis=0)
    n *= np.sign(np.einsum("ij,ij->i", n, a - centre))[:, None]
    dist = (vertices @ n.T) - np.einsum("ij,ij->i", n, a)[None]  # (V, F) signed distance above each face
    size = float(np.ptp(vertices, axis=0).max())
    return bool(dist.max() <= rel_tol * size + 1e-9)


#: decimation never takes a piece below this many triangles: small pieces (the jaws, the metric's target)
#: keep their outline (tip IoU against the full mesh 0.965 instead of 0.905 in the render benchmark)
MIN_TRIANGLES = 64


def decimate(mesh: o3d.geometry.TriangleMesh, rate: float, min_triangles: int = MIN_TRIANGLES
             ) -> o3d.geometry.TriangleMesh:
    """Quadric decimation to ``1/rate`` of the triangles, but not below ``min_triangles``.

    Rate 1 (or a mesh already at the floor) returns the mesh itself.
    """
    n = len(mesh.triangles)
    target = max(min_triangles, round(n / rate))
    if rate <= 1.0 or target >= n:
        return mesh
    out = mesh.simplify_quadric_decimation(target_number_of_triangles=target)
    out.remove_unreferenced_vertices()
    return out


#: The worst-view silhouette IoU a decimated piece must keep against its full mesh (user CAD). 0.9: the
#: jaws are a few pixels wide in a frame, so a piece that loses more than a tenth of its silhouette visibly
#: changes R; the built-in pieces keep 1.0.
DECIMATION_TOLERANCE = 0.9


def decimation_fidelity(mesh: o3d.geometry.TriangleMesh, rate: float, size: int = 160) -> float:
    """Worst IoU over six orthographic views between the silhouettes of ``mesh`` and of ``decimate(mesh, rate)``."""
    def silhouettes(m):
        v = np.asarray(m.vertices)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(m.triangles).astype(np.uint32)))
        out = []
        for d in _VIEWS:
            up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
            x = np.cross(up, d)
            x /= np.linalg.norm(x)
            y = np.cross(d, x)
            g = np.linspace(-1.1 * radius, 1.1 * radius, size)
            X, Y = np.meshgrid(g, g)
            o = centre - 3 * radius * d + X.reshape(-1, 1) * x + Y.reshape(-1, 1) * y
            rays = np.concatenate([o, np.repeat(d[None], len(o), 0)], axis=1).astype(np.float32)
            out.append(np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()))
        return out

    v = np.asarray(mesh.vertices)
    centre = v.mean(axis=0)
    radius = float(np.linalg.norm(v - centre, axis=1).max()) or 1.0
    full, fast = silhouettes(mesh), silhouettes(decimate(mesh, rate))
    # a view in which the full mesh shows nothing counts as lost (0), never as a perfect match
    return float(min(iou(a, b) if a.any() else 0.0 for a, b in zip(full, fast)))


_VIEWS = [np.asarray(d, float) / np.linalg.norm(d) for d in
          ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (-1, 1, 0.5), (0.3, -1, 1))]
