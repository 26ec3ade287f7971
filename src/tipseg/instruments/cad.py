"""User CAD instruments: ``instruments/<type>/instrument.yaml`` plus one mesh file per part.

```yaml
name: my_needle_driver
units: mm                 # m | cm | mm | a number of metres per mesh unit (0.0254: inches)
parts:
  base: base.stl          # each mesh in its part frame (see tipseg.instruments.kinematics)
  wrist: wrist.ply        # or a list; {file: clevis.stl, frame: base} = labelled wrist, posed by base
  tip: tip.obj            # a rigid tip, or a hinged jaw pair:
  # tip: {upper: jaw_upper.stl, lower: jaw_lower.stl, hub: hinge.stl}   (hub optional)
  # any piece may be {file: ..., origin: {xyz: [x, y, z], rpy: [r, p, y]}}: a mesh drawn in its own link
  # frame, placed in the part frame as a URDF <visual><origin> does (metres, radians, fixed-axis r-p-y)
materials: {base: shaft}  # optional, for the synthetic renderer: shaft | metal | dark
joint_tolerance_mm: 5     # optional: how far a link's end may be from its joint (see tipseg.instruments.joints)
```
Meshes are read with Open3D (MESH_FORMATS). The instrument, all parts together, must span between
MIN_EXTENT_M and MAX_EXTENT_M once scaled to metres: a few microns or several metres is a units mistake.
The links must meet at the joints (:func:`tipseg.instruments.joints.joint_gaps`): a mesh left in its own
link frame (no ``origin``) is an error that gives each gap in millimetres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d
import yaml
from pydantic import Field

from tipseg.config import StrictModel, load_yaml_config
from tipseg.errors import TipsegError
from tipseg.instruments.builtin import BUILTIN_MODELS, builtin_model
from tipseg.instruments.model import InstrumentModel, MeshPiece
from tipseg.parts import PARTS

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: What Open3D reads, plus COLLADA (.dae, the dVRK's meshes), read with trimesh and pycollada.
OPEN3D_FORMATS = (".stl", ".obj", ".ply", ".off", ".gltf", ".glb")
MESH_FORMATS = (*OPEN3D_FORMATS, ".dae")
#: A surgical instrument's parts span millimetres (jaws) to about half a metre (a shaft).
MIN_EXTENT_M, MAX_EXTENT_M = 0.002, 2.0


class Origin(StrictModel):
    """Where a mesh's own frame lies in the part frame, URDF style: ``T = Trans(xyz) Rz(y) Ry(p) Rx(r)``."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: metres, whatever ``units`` says (as in URDF)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: radians, fixed-axis roll, pitch, yaw

    @property
    def matrix(self) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        if not np.all(np.isfinite([*self.xyz, *self.rpy])):
            raise TipsegError(f"origin {{xyz: {list(self.xyz)}, rpy: {list(self.rpy)}}}: not finite")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", self.rpy).as_matrix()  # extrinsic x, y, z = URDF's rpy
        T[:3, 3] = self.xyz
        return T


class PosedFile(StrictModel):
    """One mesh file with an optional ``origin`` (its frame in the part frame) and an optional ``frame``: a
    piece labelled as one part but posed by another part's frame."""

    file: str
    frame: Literal["base", "wrist", "tip"] | None = None
    origin: Origin | None = None


class JawPair(StrictModel):
    """Two jaws hinged about the tip frame's x axis, and optionally a rigid hub."""

    upper: str | PosedFile
    lower: str | PosedFile
    hub: str | PosedFile | None = None


class PartFiles(StrictModel):
    base: str | PosedFile | list[str | PosedFile]
    wrist: str | PosedFile | list[str | PosedFile]
    tip: str | PosedFile | JawPair


class InstrumentSpec(StrictModel):
    """The contents of ``instrument.yaml``."""

    name: str
    units: Literal["m", "cm", "mm"] | float = "m"

    @property
    def scale(self) -> float:
        """Metres per mesh unit."""
        if isinstance(self.units, str):
            return UNITS[self.units]
        if not self.units > 0:
            raise TipsegError(f"units: {self.units} must be m, cm, mm or a positive number of metres per mesh unit")
        return float(self.units)
    parts: PartFiles
    materials: dict[Literal["base", "wrist", "tip"], Literal["shaft", "metal", "dark"]] = Field(default_factory=dict)
    #: how far (mm) a link's end may lie from its joint before loading refuses the model
    joint_tolerance_mm: float = Field(5.0, gt=0)


def read_mesh(path: Path, scale: float) -> o3d.geometry.TriangleMesh:
    """Read a triangle mesh, scaled to metres; a missing, unreadable or empty file raises TipsegError."""
    if not path.is_file():
        raise TipsegError("mesh file not found", path)
    if path.suffix.lower() not in MESH_FORMATS:
        raise TipsegError(f"unsupported mesh format {path.suffix!r}; supported: {', '.join(MESH_FORMATS)}", path)
    mesh = _read_collada(path, scale) if path.suffix.lower() == ".dae" else o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise TipsegError("mesh has no triangles (unreadable or empty file, or a point cloud)", path)
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise TipsegError(f"{int((~np.isfinite(np.asarray(mesh.vertices))).any(axis=1).sum())} vertices are NaN or "
                          "infinite", path)
    mesh.remove_duplicated_vertices()  # STL stores each triangle's corners apart: decimation needs them joined
    mesh.scale(scale, center=np.zeros(3))
    mesh.compute_vertex_normals()
    return mesh


def _read_collada(path: Path, scale: float) -> o3d.geometry.TriangleMesh:
    """A COLLADA file's geometry (every node, its transforms applied) as one Open3D mesh, in the file's units.

    A ``<unit meter="...">`` other than instrument.yaml's ``units`` is an error: the two must agree, so a
    mesh is never scaled twice or not at all."""
    import re

    import trimesh
    from collada.common import DaeError

    head = path.read_bytes()[:4096].decode("utf-8", "replace")
    unit = re.search(r'<unit[^>]*meter\s*=\s*"([^"]+)"', head)
    if unit is not None and not np.isclose(float(unit.group(1)), scale, rtol=1e-6):
        raise TipsegError(f"the COLLADA file says 1 unit = {float(unit.group(1)):g} m but instrument.yaml's units "
                          f"give {scale:g} m: make them agree (units: {float(unit.group(1)):g})", path)
    try:
        tm = trimesh.load(str(path), force="mesh")
    except (DaeError, ValueError, KeyError, IndexError, AttributeError) as err:  # what a bad file raises in pycollada
        raise TipsegError(f"COLLADA file not readable ({type(err).__name__}: {err})", path) from None
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(tm.vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(tm.faces, dtype=np.int32)))
    return mesh


def _read_piece(folder: Path, item: str | PosedFile, scale: float) -> o3d.geometry.TriangleMesh:
    if isinstance(item, str):
        return read_mesh(folder / item, scale)
    mesh = read_mesh(folder / item.file, scale)
    if item.origin is not None:
        try:
            mesh.transform(item.origin.matrix)
        except TipsegError as err:
            raise TipsegError(err.problem, folder / "instrument.yaml") from None
    return mesh


def load_cad_instrument(folder: str | Path, check_joints: bool = True) -> InstrumentModel:
    """Load an instrument folder (``instrument.yaml`` + meshes).

    ``check_joints``: refuse a model whose links do not meet at the joints (``tipseg show --instrument``
    loads without it, to draw what is wrong)."""
    from tipseg.instruments.joints import check_joint_gaps

    folder = Path(folder)
    spec = load_yaml_config(InstrumentSpec, folder / "instrument.yaml")
    try:
        scale = spec.scale
    except TipsegError as err:
        raise TipsegError(err.problem, folder / "instrument.yaml") from None
    default_material = {"base": "shaft", "wrist": "metal", "tip": "metal"}
    pieces = []
    for part in PARTS:
        material = spec.materials.get(part, default_material[part])
        files = getattr(spec.parts, part)
        if isinstance(files, JawPair):
            for item, hinge in ((files.upper, +1), (files.lower, -1), (files.hub, 0)):
                if item is None:
                    continue
                frame = item.frame if isinstance(item, PosedFile) else None
                if hinge and frame not in (None, "tip"):
                    raise TipsegError(f"parts.tip: a jaw is posed by the tip frame, not {frame!r}", folder / "instrument.yaml")
                pieces.append(MeshPiece(part, _read_piece(folder, item, scale), hinge=hinge, material=material,
                                        frame=None if frame in (None, "tip") else frame))
        else:
            for item in files if isinstance(files, list) else [files]:
                frame = item.frame if isinstance(item, PosedFile) and item.frame != part else None
                # e.g. the clevis on the roll link: labelled wrist, posed by base
                pieces.append(MeshPiece(part, _read_piece(folder, item, scale), material=material, frame=frame))
    points = np.concatenate([np.asarray(pc.mesh.vertices) for pc in pieces])
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    if not MIN_EXTENT_M <= extent <= MAX_EXTENT_M:
        raise TipsegError(f"the instrument spans {extent:.3g} m with units {spec.units!r}; an instrument spans "
                          f"{MIN_EXTENT_M * 1000:g} mm to {MAX_EXTENT_M:g} m: are the units right? (units: m, cm, mm, or a "
                          "number of metres per mesh unit)", folder / "instrument.yaml")
    model = InstrumentModel(spec.name, pieces, f"CAD model from {folder}", check_decimation=True)
    if check_joints:
        check_joint_gaps(model, spec.joint_tolerance_mm / 1000.0, folder / "instrument.yaml")
    return model


def write_cad_instrument(model: InstrumentModel, folder: str | Path, units: str = "mm") -> Path:
    """Write ``model`` as an instrument folder (PLY meshes), e.g. to start a CAD model from a built-in one."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scale = 1.0 / UNITS[units]
    parts: dict = {}
    for part in PARTS:
        own = [pc for pc in model.pieces if pc.part == part and pc.frame in (None, part)]
        groups = {key: [pc.mesh for pc in own if pc.hinge == h] for key, h in (("", 0), ("_upper", 1), ("_lower", -1))}
        names = {key: _write_merged(folder / f"{part}{key}.ply", meshes, scale)
                 for key, meshes in groups.items() if meshes}
        if "_upper" in names:
            parts[part] = {"upper": names["_upper"], "lower": names["_lower"]} | ({"hub": names[""]} if "" in names else {})
        else:
            parts[part] = names[""]
        posed = [pc for pc in model.pieces if pc.part == part and pc.frame not in (None, part)]
        if posed and part != "tip":
            parts[part] = [parts[part]] + [
                {"file": _write_merged(folder / f"{part}_on_{pc.frame}_{i}.ply", [pc.mesh], scale), "frame": pc.frame}
                for i, pc in enumerate(posed)]
    materials = {pc.part: pc.material for pc in model.pieces}
    doc = {"name": model.name, "units": units, "parts": parts, "materials": materials}
    (folder / "instrument.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return folder


def _write_merged(path: Path, meshes: list[o3d.geometry.TriangleMesh], scale: float) -> str:
    mesh = o3d.geometry.TriangleMesh()
    for m in meshes:
        mesh += m
    mesh.scale(scale, center=np.zeros(3))
    o3d.io.write_triangle_mesh(str(path), mesh)
    return path.name


def load_instrument(spec: str, dataset_root: str | Path | None = None, check_joints: bool = True) -> InstrumentModel:
    """Resolve a ``dataset.yaml`` instrument entry: ``builtin:<model>`` or a folder relative to the dataset."""
    if spec.startswith("builtin:"):
        return builtin_model(spec.split(":", 1)[1])
    if dataset_root is None:
        raise TipsegError(f"instrument {spec!r} is a folder but no dataset root was given")
    folder = (Path(dataset_root) / spec).resolve()
    root = Path(dataset_root).resolve()
    if root not in folder.parents and folder != root:
        raise TipsegError(f"instrument folder {spec!r} lies outside the dataset", Path(dataset_root) / "dataset.yaml")
    if not (folder / "instrument.yaml").is_file():
        hint = f" (built-ins: {', '.join('builtin:' + n for n in BUILTIN_MODELS)})"
        raise TipsegError(f"instrument {spec!r}: no instrument.yaml in {folder}{hint}", Path(dataset_root) / "dataset.yaml")
    return load_cad_instrument(folder, check_joints=check_joints)
