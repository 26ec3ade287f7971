"""Forward kinematics of a da Vinci patient-side manipulator (PSM) and its instrument.

The chain is the dVRK large needle driver's, in modified (Craig) Denavit-Hartenberg form, where each link
transform is

    T_{i-1,i} = Rot_x(alpha_i) Trans_x(a_i) Rot_z(theta_i + offset_i) Trans_z(d_i + offset_d_i)

| joint            | type      | alpha  | a      | theta / d offset | d       |
|------------------|-----------|--------|--------|------------------|---------|
| 1 outer yaw      | revolute  | +pi/2  | 0      | +pi/2            | 0       |
| 2 outer pitch    | revolute  | -pi/2  | 0      | -pi/2            | 0       |
| 3 insertion      | prismatic | +pi/2  | 0      | d - 0.4318 m     | q3      |
| 4 outer roll     | revolute  | 0      | 0      | 0                | 0.4162  |
| 5 wrist pitch    | revolute  | -pi/2  | 0      | -pi/2            | 0       |
| 6 wrist yaw      | revolute  | -pi/2  | 0.0091 | -pi/2            | 0       |

Part frames (the poses a kinematics log carries for each instrument part):

* ``base`` = frame 4: on the shaft axis at the wrist-pitch axis, z along the shaft towards the tip.
* ``wrist`` = frame 5: at the pitch axis, x along the 9.1 mm wrist link, z = the pitch axis.
* ``tip`` = frame 6 turned by the dVRK tool-tip rotation: at the yaw axis (the jaw hinge), z along the
  jaws, x = the yaw axis about which each jaw turns by +-jaw/2.

The chain is rooted at the remote centre of motion (RCM). ``rcm`` is given as a pose whose z axis is the
shaft direction into the body at zero outer yaw/pitch, so a user places an arm without knowing the dVRK's
base-frame convention. Written by hand because no installed library ships the dVRK chain; the matrix
algebra itself is numpy and scipy's Rotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tipseg.geometry import Pose

#: The jaw range of the large needle driver (radians); negative = closed with grip force.
JAW_RANGE = (np.deg2rad(-40.0), np.deg2rad(80.0))
#: Joint limits of a dVRK PSM carrying the large needle driver (radians; insertion in metres), in
#: :class:`PSMJoints` order. Source: jhu-dvrk/sawIntuitiveResearchKit, ``share/kinematic/psm.json`` (outer
#: yaw +-270 deg, outer pitch +-53 deg, insertion 0-240 mm) and ``share/tool/LARGE_NEEDLE_DRIVER_400006.json``
#: (roll +-260 deg, wrist pitch and wrist yaw +-80 deg), as ``qmin``/``qmax`` of their DH links.
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "yaw": (-4.71239, 4.71239),
    "pitch": (-0.925025, 0.925025),
    "insertion": (0.0, 0.24),
    "roll": (-4.53786, 4.53786),
    "wrist_pitch": (-1.39626, 1.39626),
    "wrist_yaw": (-1.39626, 1.39626),
}
JOINT_NAMES: tuple[str, ...] = tuple(JOINT_LIMITS)


def wrap_angles(q: np.ndarray) -> np.ndarray:
    """``q`` (N, 6) with the revolute joints wrapped into (-pi, pi] (an inverse kinematics fit may land a
    full turn away); the insertion is kept."""
    q = np.array(q, dtype=np.float64, copy=True)
    rev = [0, 1, 3, 4, 5]
    q[:, rev] = np.angle(np.exp(1j * q[:, rev]))
    return q


def outside_joint_limits(q: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(N, 6) bool: which joint of which row lies outside :data:`JOINT_LIMITS` (NaN counts as outside)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 6)
    lo = np.array([v[0] for v in JOINT_LIMITS.values()]) - tol
    hi = np.array([v[1] for v in JOINT_LIMITS.values()]) + tol
    with np.errstate(invalid="ignore"):
        return ~((q >= lo) & (q <= hi))
ROLL_LINK_D = 0.4162
INSERTION_OFFSET = -0.4318
WRIST_LINK_A = 0.0091
#: dVRK tool-tip rotation applied after frame 6 (its translation, 10.2 mm along the jaws, is not part of
#: our tip frame: we keep the hinge as origin so the jaws turn about it).
_TOOLTIP_ROTATION = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class PSMJoints:
    """Joint values of a PSM with its instrument (radians; insertion in metres).

    ``insertion`` is the dVRK joint 3 value: the wrist-pitch axis lies ``insertion - 0.0156`` m beyond
    the RCM along the shaft.
    """

    yaw: float = 0.0
    pitch: float = 0.0
    insertion: float = 0.12
    roll: float = 0.0
    wrist_pitch: float = 0.0
    wrist_yaw: float = 0.0
    jaw: float = 0.3

    def clipped(self) -> PSMJoints:
        """The same joints with the jaw inside its mechanical range."""
        lo, hi = JAW_RANGE
        return PSMJoints(self.yaw, self.pitch, self.insertion, self.roll, self.wrist_pitch, self.wrist_yaw,
                         float(np.clip(self.jaw, lo, hi)))


def modified_dh(alpha: float, a: float, theta: float, d: float) -> np.ndarray:
    """``Rot_x(alpha) Trans_x(a) Rot_z(theta) Trans_z(d)`` as a 4x4 matrix."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -d * sa],
        [st * sa, ct * sa, ca, d * ca],
        [0.0, 0.0, 0.0, 1.0],
    ])


def psm_link_transforms(q: PSMJoints) -> list[np.ndarray]:
    """The six link transforms ``T_{i-1,i}`` of the chain for joint values ``q``."""
    h = np.pi / 2
    return [
        modified_dh(+h, 0.0, q.yaw + h, 0.0),
        modified_dh(-h, 0.0, q.pitch - h, 0.0),
        modified_dh(+h, 0.0, 0.0, q.insertion + INSERTION_OFFSET),
        modified_dh(0.0, 0.0, q.roll, ROLL_LINK_D),
        modified_dh(-h, 0.0, q.wrist_pitch - h, 0.0),
        modified_dh(-h, WRIST_LINK_A, q.wrist_yaw - h, 0.0),
    ]


def _chain(q: PSMJoints) -> list[np.ndarray]:
    """Cumulative transforms ``T_0i`` for i = 1..6 in the dVRK base frame."""
    out, T = [], np.eye(4)
    for link in psm_link_transforms(q):
        T = T @ link
        out.append(T)
    return out


# The rotation taking the dVRK base frame to our RCM convention (shaft = +z at zero yaw/pitch).
_R_RCM_FROM_DVRK = np.linalg.inv(_chain(PSMJoints(yaw=0.0, pitch=0.0))[2][:3, :3])
_T_RCM_FROM_DVRK = np.eye(4)
_T_RCM_FROM_DVRK[:3, :3] = _R_RCM_FROM_DVRK
_T_TIP_FROM_6 = np.eye(4)
_T_TIP_FROM_6[:3, :3] = _TOOLTIP_ROTATION


def forward_kinematics(joints: PSMJoints, rcm: Pose | None = None) -> dict[str, Pose]:
    """Poses of the ``base``, ``wrist`` and ``tip`` part frames in the world.

    ``T_world,part = T_world,rcm  T_rcm,dvrk  T_0i(q)`` with i = 4 (base), 5 (wrist) and
    6 followed by the tool-tip rotation (tip).
    """
    rcm = rcm or Pose.identity()
    T = _chain(joints)
    root = rcm.matrix @ _T_RCM_FROM_DVRK
    return {
        "base": Pose.from_matrix(root @ T[3]),
        "wrist": Pose.from_matrix(root @ T[4]),
        "tip": Pose.from_matrix(root @ T[5] @ _T_TIP_FROM_6),
    }
