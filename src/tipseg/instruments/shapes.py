"""Mesh primitives for the procedural instruments.

Open3D's primitives (cylinder, box, sphere) cover the shaft and pins; jaws are tapered, curved bars,
which no installed library builds, so :func:`loft` sweeps a rounded-rectangle section along a centre line
by hand. Everything is in metres and returns a legacy ``open3d.geometry.TriangleMesh`` with normals.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import open3d as o3d


def _mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    m.compute_vertex_normals()
    return m


def transformed(mesh: o3d.geometry.TriangleMesh, T: np.ndarray) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh(mesh)
    out.transform(T)
    return out


def merge(meshes: list[o3d.geometry.TriangleMesh]) -> o3d.geometry.TriangleMesh:
    out = o3d.geometry.TriangleMesh()
    for m in meshes:
        out += m
    out.compute_vertex_normals()
    return out


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def cylinder_z(radius: float, z0: float, z1: float, resolution: int = 40, split: int = 4,
               radius_end: float | None = None) -> o3d.geometry.TriangleMesh:
    """A closed cylinder (or frustum if ``radius_end``) along z from ``z0`` to ``z1``."""
    if radius_end is None:
        m = o3d.geometry.TriangleMesh.create_cylinder(radius, z1 - z0, resolution, split)
        m.translate((0.0, 0.0, (z0 + z1) / 2))
        m.compute_vertex_normals()
        return m
    def r(t):
        return radius + t * (radius_end - radius)

    return loft(lambda t: np.stack([0 * t, 0 * t, z0 + t * (z1 - z0)], 1), r, r,
                stations=split + 1, section=resolution, corner=1.0)


def loft(centre: Callable[[np.ndarray], np.ndarray], half_width: Callable[[np.ndarray], np.ndarray],
         half_height: Callable[[np.ndarray], np.ndarray], stations: int = 24, section: int = 16,
         corner: float = 0.45, y_offset: Callable[[np.ndarray], np.ndarray] | None = None,
         cap: bool = True) -> o3d.geometry.TriangleMesh:
    """Sweep a rounded-rectangle section along ``centre(t)``, t in [0, 1], which runs roughly along +z.

    The section at t spans x in [-w(t), w(t)] and y in [-h(t), h(t)] (+ ``y_offset(t)``), with corners
    rounded by ``corner`` (0 = box, 1 = ellipse; a superellipse exponent in between). Ends are capped.
    """
    t = np.linspace(0.0, 1.0, stations)
    c = centre(t)
    w, h = half_width(t), half_height(t)
    dy = y_offset(t) if y_offset is not None else np.zeros_like(t)
    phi = np.linspace(0, 2 * np.pi, section, endpoint=False)
    p = 2.0 / max(corner, 1e-3)  # superellipse exponent: 2 = ellipse, large = box
    cx = np.sign(np.cos(phi)) * np.abs(np.cos(phi)) ** (2 / p)
    cy = np.sign(np.sin(phi)) * np.abs(np.sin(phi)) ** (2 / p)
    verts = np.empty((stations, section, 3))
    verts[:, :, 0] = c[:, :1] + w[:, None] * cx[None]
    verts[:, :, 1] = c[:, 1:2] + dy[:, None] + h[:, None] * cy[None]
    verts[:, :, 2] = np.repeat(c[:, 2:3], section, axis=1)
    verts = verts.reshape(-1, 3)
    tris = []
    for i in range(stations - 1):
        a0, b0 = i * section, (i + 1) * section
        for j in range(section):
            j1 = (j + 1) % section
            tris.append((a0 + j, b0 + j1, b0 + j))  # counter-clockwise seen from outside
            tris.append((a0 + j, a0 + j1, b0 + j1))
    if cap:
        first = len(verts)
        last = first + 1
        verts = np.vstack([verts, c[0] + [0, dy[0], 0], c[-1] + [0, dy[-1], 0]])
        end = (stations - 1) * section
        for j in range(section):
            j1 = (j + 1) % section
            tris.append((first, j1, j))
            tris.append((last, end + j, end + j1))
    return _mesh(verts, np.array(tris))
