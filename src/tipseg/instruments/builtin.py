"""Procedural da Vinci-style instruments (8 mm EndoWrist class), built in so no CAD is needed.

Sizes follow the real instruments: an 8 mm shaft (radius 4 mm), 9.1 mm between the wrist pitch and yaw
axes (the dVRK chain's ``a``), jaws of 10-13 mm. Part frames are those of
:mod:`tipseg.instruments.kinematics`: base z along the shaft with the origin at the pitch axis; wrist x
along the link to the yaw axis, z = pitch axis, y = yaw-axis direction; tip z along the jaws, x = hinge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tipseg.instruments.kinematics import WRIST_LINK_A
from tipseg.instruments.model import InstrumentModel, MeshPiece
from tipseg.instruments.shapes import cylinder_z, loft, merge, rot_x, rot_y, transformed, translation

SHAFT_RADIUS = 0.004
SHAFT_LENGTH = 0.40


@dataclass(frozen=True)
class JawShape:
    """Shape of one jaw: length, half widths at root and end, half thickness, sideways curve, window."""

    length: float
    root_half_width: float
    end_half_width: float
    half_thickness: float
    curve: float = 0.0  # sideways (x) offset of the jaw end, metres, growing as t^2
    fenestration: bool = False
    pointed: bool = False


def _shaft() -> list[MeshPiece]:
    shaft = cylinder_z(SHAFT_RADIUS, -SHAFT_LENGTH, -0.0075, resolution=40, split=24)
    collar = cylinder_z(SHAFT_RADIUS * 1.02, -0.0075, -0.0040, resolution=40, split=2)
    return [MeshPiece("base", shaft, material="shaft"), MeshPiece("base", collar, material="metal")]


def _wrist() -> list[MeshPiece]:
    a = WRIST_LINK_A
    # knuckle around the pitch axis (wrist z), the link along wrist x, the hub around the yaw axis (wrist y)
    knuckle = cylinder_z(0.0036, -0.0034, 0.0034, resolution=32, split=2)
    link = transformed(cylinder_z(0.0033, -0.0010, a, resolution=32, split=4, radius_end=0.0026), rot_y(np.pi / 2))
    hub = transformed(cylinder_z(0.0026, -0.0026, 0.0026, resolution=28, split=2), translation(a, 0, 0) @ rot_x(-np.pi / 2))
    pins = [cylinder_z(0.0011, -0.0039, 0.0039, resolution=12, split=1),
            transformed(cylinder_z(0.0009, -0.0030, 0.0030, resolution=12, split=1),
                        translation(a, 0, 0) @ rot_x(-np.pi / 2))]
    # separate convex pieces let the renderer fill their projections without casting rays
    return [MeshPiece("wrist", m, material="metal") for m in (knuckle, link, hub)] + \
           [MeshPiece("wrist", m, material="dark") for m in pins]


def _jaw(shape: JawShape, side: int) -> o3d.geometry.TriangleMesh:  # noqa: F821
    """One jaw along +z from the hinge; ``side`` +1 = upper (towards +y), -1 = lower."""
    L, gap = shape.length, 0.00015

    def centre(t):
        return np.stack([shape.curve * t**2, 0 * t, 0.0012 + t * (L - 0.0012)], 1)

    def half_width(t):
        w = shape.root_half_width + (shape.end_half_width - shape.root_half_width) * t
        return w * (np.sqrt(np.clip(1 - t, 0, 1)) * 0.85 + 0.15) if shape.pointed else w

    def half_height(t):
        return shape.half_thickness * (1.0 - 0.35 * t)

    def y_offset(t):
        return side * (half_height(t) + gap)

    if not shape.fenestration:
        return loft(centre, half_width, half_height, stations=28, section=16, corner=0.5, y_offset=y_offset)
    # fenestrated (Cadiere): a solid root and end joined by two side rails around an open window
    def sub(t0, t1, dx=0.0, w=None):
        def c(t):
            return centre(t0 + t * (t1 - t0)) + [dx, 0, 0]
        return loft(c, (lambda t: w + 0 * t) if w else (lambda t: half_width(t0 + t * (t1 - t0))),
                    lambda t: half_height(t0 + t * (t1 - t0)), stations=10, section=12, corner=0.5,
                    y_offset=lambda t: y_offset(t0 + t * (t1 - t0)))
    rail = shape.end_half_width * 0.32
    parts = [sub(0.0, 0.25), sub(0.80, 1.0)]
    for sx in (-1, 1):
        parts.append(sub(0.22, 0.83, dx=sx * (shape.end_half_width - rail), w=rail))
    return merge(parts)


def _tip(shape: JawShape) -> list[MeshPiece]:
    hinge_hub = cylinder_z(0.0021, -0.0024, 0.0024, resolution=24, split=1)
    hinge_hub = transformed(hinge_hub, rot_y(np.pi / 2))  # along x, the hinge axis
    return [MeshPiece("tip", hinge_hub, material="metal"),
            MeshPiece("tip", _jaw(shape, +1), hinge=+1, material="metal"),
            MeshPiece("tip", _jaw(shape, -1), hinge=-1, material="metal")]


_JAWS: dict[str, tuple[JawShape, str]] = {
    "large_needle_driver": (JawShape(0.0105, 0.0024, 0.0016, 0.0010),
                            "Large needle driver: broad, flat, blunt 10.5 mm jaws."),
    "maryland_bipolar_forceps": (JawShape(0.0120, 0.0021, 0.0010, 0.0009, curve=0.0022),
                                 "Maryland bipolar forceps: slender 12 mm jaws curved to one side."),
    "cadiere_forceps": (JawShape(0.0130, 0.0023, 0.0019, 0.0009, fenestration=True),
                        "Cadiere forceps: long 13 mm fenestrated jaws."),
    "curved_scissors": (JawShape(0.0100, 0.0019, 0.0004, 0.0007, curve=0.0018, pointed=True),
                        "Monopolar curved scissors: thin, pointed 10 mm curved blades."),
}
BUILTIN_MODELS: tuple[str, ...] = tuple(_JAWS)
_CACHE: dict[str, InstrumentModel] = {}


def builtin_model(name: str) -> InstrumentModel:
    """The procedural model ``name`` (one of :data:`BUILTIN_MODELS`), built once per process."""
    from tipseg.errors import TipsegError

    if name not in _JAWS:
        raise TipsegError(f"unknown built-in instrument {name!r}; choose one of {list(BUILTIN_MODELS)}")
    if name not in _CACHE:
        shape, description = _JAWS[name]
        _CACHE[name] = InstrumentModel(name, _shaft() + _wrist() + _tip(shape), description)
    return _CACHE[name]
