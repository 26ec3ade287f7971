"""The kinematics correction: a camera pose correction plus per-arm terms along each instrument's chain.

For the logged camera ``C`` and an arm's logged part poses ``B`` (base), ``W`` (wrist), ``T`` (tip), all
in the world, the corrected poses are

    C' = C E                                     E = (R_c, t_c): the hand-eye correction, camera frame
    B' = Trans(tau) B Rot(omega)                 omega: base-frame rotation vector (z = the roll)
    W' = B' (B^-1 W) Rz(pitch)                   the wrist-pitch joint turns about the wrist frame's z
    T' = W' (W^-1 T) Rx(yaw)                     the wrist-yaw joint turns about the tip frame's x
    jaw' = jaw + djaw                            the jaw opening (each jaw turns by -/+ jaw/2 about that x)

with ``tau`` a translation in the logged camera frame. Each wrist term is a rotation about that joint's
own axis, through its origin (tipseg.instruments.kinematics: wrist z = the pitch axis, tip x = the yaw
axis), so a corrected arm is still a valid chain, whatever the logged joint values; the logged relative
transforms ``B^-1 W`` and ``W^-1 T`` carry the joint values (and any small inconsistency of the log)
unchanged, and the zero correction gives the logged poses exactly. A log without a jaw column is
corrected from the renderer's default opening (tipseg.instruments.model.DEFAULT_JAW).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.geometry import Pose
from tipseg.instruments.model import logged_jaw
from tipseg.instruments.shapes import rot_x, rot_z
from tipseg.parts import PARTS


@dataclass(frozen=True)
class ArmCorrection:
    """One arm's terms: ``omega`` (base-frame rotation vector), ``tau`` (metres, camera frame), wrist angles
    and the jaw opening (radians)."""

    omega: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tau: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wrist_pitch: float = 0.0
    wrist_yaw: float = 0.0
    jaw: float = 0.0

    @property
    def vector(self) -> np.ndarray:
        """``(omega (3), tau (3), wrist pitch, wrist yaw, jaw)``."""
        return np.array([*self.omega, *self.tau, self.wrist_pitch, self.wrist_yaw, self.jaw])


@dataclass(frozen=True)
class Correction:
    """The camera correction ``E`` (a pose in the logged camera frame) and the per-arm terms, by arm name."""

    camera: Pose = field(default_factory=Pose.identity)
    arms: dict[str, ArmCorrection] = field(default_factory=dict)

    @staticmethod
    def camera_vector(pose: Pose) -> np.ndarray:
        return np.concatenate([pose.rotation.as_rotvec(), pose.position])

    @staticmethod
    def camera_from_vector(v) -> Pose:
        v = np.asarray(v, dtype=np.float64)
        return Pose(v[3:6], Rotation.from_rotvec(v[0:3]).as_quat())

    def apply(self, kinematics):
        """A corrected :class:`tipseg.data.FrameKinematics` (same arms, instruments, jaw and timestamps)."""
        from tipseg.data.kinematics import ArmKinematics, FrameKinematics

        C = kinematics.camera
        arms = {}
        for name, arm in kinematics.arms.items():
            c = self.arms.get(name)
            if c is None or not np.any(c.vector):
                arms[name] = arm
                continue
            parts = corrected_parts(arm.parts, C, c)
            arms[name] = ArmKinematics(arm.arm, arm.instrument_type, parts, corrected_jaw(arm.jaw, c), arm.timestamp_s)
        return FrameKinematics(kinematics.timestamp_s, C @ self.camera, arms)


def corrected_jaw(jaw: float | None, c: ArmCorrection) -> float | None:
    """The corrected jaw opening: ``jaw + c.jaw`` (from the renderer's default when the log has none)."""
    if c.jaw == 0.0:
        return jaw
    return logged_jaw(jaw) + c.jaw


def corrected_parts(parts: dict[str, Pose], camera: Pose, c: ArmCorrection) -> dict[str, Pose]:
    """The corrected world poses of one arm's parts (the module docstring's equations)."""
    B, W, T = (parts[p].matrix for p in PARTS)
    tau_world = camera.rotation.apply(np.asarray(c.tau))  # tau is given in the logged camera frame
    Bn = B.copy()
    Bn[:3, :3] = B[:3, :3] @ Rotation.from_rotvec(np.asarray(c.omega)).as_matrix()
    Bn[:3, 3] = B[:3, 3] + tau_world
    Wn = Bn @ np.linalg.solve(B, W) @ rot_z(c.wrist_pitch)
    Tn = Wn @ np.linalg.solve(W, T) @ rot_x(c.wrist_yaw)
    return {p: Pose.from_matrix(m) for p, m in zip(PARTS, (Bn, Wn, Tn), strict=True)}
