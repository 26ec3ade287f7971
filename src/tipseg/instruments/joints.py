"""Do an instrument's links meet at the joints? The check that catches CAD left in its own link frames.

At zero joint values the chain's two wrist joints are points fixed in the part frames
(:mod:`tipseg.instruments.kinematics`):

* the wrist-pitch axis point J1: the origin of both the base and the wrist frame;
* the jaw hinge (yaw axis) point J2: the tip frame's origin, ``WRIST_LINK_A`` along the wrist frame's x.

Each rigid link (the pieces posed by one part frame, jaws closed) must reach its joints: the base's far
end (its largest z, the shaft runs along base z towards the tip) at J1; the wrist's near end (smallest
x) at J1 and its far end (largest x) at J2; the tip's near end (smallest z, the jaws run along tip z) at
J2. A gap is the distance from the joint to that end of the link's bounding box, measured along the link
and sideways (a link shifted sideways misses the joint too). And each link must run along its axis (the
shaft back along base z, the wrist link along wrist x, the jaws along tip z): a mesh turned in its own
frame reaches further sideways than along it (AMBF's raw gripper meshes: the jaws along y). The built-in models' largest gap is 4.0 mm
(the shaft's collar stops 4 mm short of the pitch axis, where the wrist's knuckle, 3.6 mm in radius,
takes over); the default tolerance is 5 mm. A mesh left in its own link frame misses by centimetres: a
URDF shaft whose frame is at the tool's base puts the far end 400 mm away.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tipseg.errors import TipsegError
from tipseg.instruments.kinematics import WRIST_LINK_A
from tipseg.instruments.model import InstrumentModel

#: Default tolerance (metres) of a link's end from its joint.
JOINT_TOLERANCE_M = 0.005


@dataclass(frozen=True)
class JointGap:
    link: str  #: base | wrist | tip (the posing frame)
    end: str  #: which end of the link, in words
    joint: str  #: which joint it should reach
    gap_m: float
    #: for an axis check: how far the link reaches along its axis and sideways (metres); else None
    reach: tuple[float, float] | None = None

    def flagged(self, tolerance_m: float) -> bool:
        return self.gap_m > (0.0 if self.reach is not None else tolerance_m)

    def __str__(self) -> str:
        if self.reach is not None:
            return (f"{self.link} reaches {1000 * self.reach[1]:.1f} mm sideways but {1000 * self.reach[0]:.1f} mm "
                    f"along its axis ({self.end})")
        return f"{self.link}'s {self.end} is {1000 * self.gap_m:.1f} mm from the {self.joint}"


def _link_vertices(model: InstrumentModel) -> dict[str, np.ndarray]:
    """Each link's vertices in its own frame, jaws closed (full-resolution meshes)."""
    out: dict[str, list[np.ndarray]] = {"base": [], "wrist": [], "tip": []}
    for pc in model.pieces:
        v = np.asarray(pc.mesh.vertices)
        T = pc.local_transform(0.0)
        out[pc.frame or pc.part].append(v @ T[:3, :3].T + T[:3, 3])
    return {k: np.concatenate(v) for k, v in out.items() if v}


def _gap(v: np.ndarray, axis: int, value: float, end: str, joint: np.ndarray) -> float:
    """Distance from ``joint`` to the face of ``v``'s bounding box at its ``end`` (min/max) along ``axis``."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    along = abs((hi if end == "max" else lo)[axis] - value)
    side = [k for k in range(3) if k != axis]
    lateral = np.linalg.norm(np.maximum(0.0, np.maximum(lo[side] - joint[side], joint[side] - hi[side])))
    return float(np.hypot(along, lateral))


def joint_gaps(model: InstrumentModel) -> list[JointGap]:
    """The four gaps of the module docstring (links without pieces are skipped)."""
    v = _link_vertices(model)
    j1, j2w, j2 = np.zeros(3), np.array([WRIST_LINK_A, 0.0, 0.0]), np.zeros(3)
    out = []
    if "base" in v:
        out.append(JointGap("base", "far end (largest z)", "wrist-pitch axis (wrist frame origin)",
                            _gap(v["base"], 2, 0.0, "max", j1)))
    if "wrist" in v:
        out.append(JointGap("wrist", "near end (smallest x)", "wrist-pitch axis (wrist frame origin)",
                            _gap(v["wrist"], 0, 0.0, "min", j1)))
        out.append(JointGap("wrist", "far end (largest x)", "jaw hinge (tip frame origin)",
                            _gap(v["wrist"], 0, WRIST_LINK_A, "max", j2w)))
    if "tip" in v:
        out.append(JointGap("tip", "near end (smallest z)", "jaw hinge (tip frame origin)",
                            _gap(v["tip"], 2, 0.0, "min", j2)))
    # each link runs along its axis: the shaft back along base z, the wrist link along wrist x, the jaws along
    # tip z; a mesh turned in its own frame reaches further sideways than along it
    for link, axis, sign, words in (("base", 2, -1, "back along base z"), ("wrist", 0, +1, "along wrist x"),
                                    ("tip", 2, +1, "along tip z")):
        if link in v:
            along = float((sign * v[link][:, axis]).max())
            side = float(np.abs(np.delete(v[link], axis, axis=1)).max())
            out.append(JointGap(link, words, "", max(0.0, side - along), (along, side)))
    return out


def check_joint_gaps(model: InstrumentModel, tolerance_m: float = JOINT_TOLERANCE_M, where: str | Path = "") -> None:
    """Raise one :class:`TipsegError` naming every gap above ``tolerance_m``."""
    bad = [g for g in joint_gaps(model) if g.flagged(tolerance_m)]
    if bad:
        raise TipsegError(f"the pieces do not meet at the joints: {'; '.join(map(str, bad))} (tolerance "
                          f"{1000 * tolerance_m:g} mm). Meshes in their own link frames? Give each piece an origin: "
                          "{file: ..., origin: {xyz: [x, y, z], rpy: [r, p, y]}} (metres, radians, as in URDF) and check "
                          "the drawing of tipseg show DATASET --instrument TYPE --out parts.png", where)
