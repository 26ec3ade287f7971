"""Kinematics errors like a real robot's, applied to what is written to kinematics.csv.

The images are rendered from the *true* motion; the kinematics rows carry:

* the endoscope pose with a per-sequence hand-eye calibration error (a rigid error in the camera
  frame, mostly along the optical axis, see :class:`tipseg.config.DeviationConfig`) and slow drift;
* instrument part poses re-run through :func:`tipseg.instruments.forward_kinematics` from joints with
  constant offsets, cable stretch (a share of each wrist angle is lost) and a jaw error;
* a clock offset: a row stamped ``t`` holds the pose of ``t - latency - jitter``.

Every random quantity is drawn at unit size and multiplied by ``scale`` afterwards, so the random
stream (and so the images) does not depend on ``scale``; ``scale = 0`` gives exact kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.config import DeviationConfig
from tipseg.geometry import Pose
from tipseg.instruments import PSMJoints
from tipseg.synth.noise import SmoothSignal

#: Slow drift: periods between one and ten minutes.
_DRIFT_BAND_HZ = (1 / 600, 1 / 60)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class KinematicsDeviation:
    """One sequence's kinematics errors; see the module docstring."""

    hand_eye: Pose  # error in the camera frame: written = true @ hand_eye @ drift(t)
    drift_rotation: tuple[SmoothSignal, SmoothSignal, SmoothSignal]  # rotation vector (rad)
    drift_translation: tuple[SmoothSignal, SmoothSignal, SmoothSignal]  # metres
    joint_offsets: np.ndarray  # (arms, 7): yaw, pitch, insertion, roll, wrist pitch, wrist yaw, jaw
    cable_stretch: float
    latency_s: float
    jitter_s: float

    def camera(self, true_pose: Pose, t: float) -> Pose:
        rv = np.array([s(t) for s in self.drift_rotation])
        drift = Pose([s(t) for s in self.drift_translation], Rotation.from_rotvec(rv).as_quat())
        return true_pose @ self.hand_eye @ drift

    def joints(self, arm: int, q: PSMJoints) -> PSMJoints:
        o = self.joint_offsets[arm]
        keep = 1.0 - self.cable_stretch
        return PSMJoints(q.yaw + o[0], q.pitch + o[1], q.insertion + o[2], q.roll + o[3],
                         q.wrist_pitch * keep + o[4], q.wrist_yaw * keep + o[5], q.jaw + o[6])

    def source_time(self, row_time: float, rng: np.random.Generator) -> float:
        """The true time whose pose a row stamped ``row_time`` holds (draws one jitter sample)."""
        return row_time - self.latency_s - self.jitter_s * float(rng.standard_normal())


def sample_deviation(cfg: DeviationConfig, n_arms: int, rng: np.random.Generator) -> KinematicsDeviation:
    s = cfg.scale
    deg = np.deg2rad
    # hand-eye: a rotation about a random axis, a translation mostly along the optical axis (z)
    angle = deg(rng.uniform(*cfg.hand_eye_rotation_deg)) * s
    axis = _unit(rng)
    lateral = _unit(rng) * np.array([1.0, 1.0, 0.0])
    lateral /= max(np.linalg.norm(lateral), 1e-9)
    a = cfg.hand_eye_axial_share
    direction = np.sqrt(1 - a**2) * lateral + a * np.array([0.0, 0.0, rng.choice([-1.0, 1.0])])
    translation = direction * rng.uniform(*cfg.hand_eye_translation_mm) * 1e-3 * s
    hand_eye = Pose(translation, Rotation.from_rotvec(axis * angle).as_quat())

    def drift(amplitude: float):
        return tuple(SmoothSignal.random(rng, amplitude * s / np.sqrt(3), *_DRIFT_BAND_HZ, terms=2) for _ in range(3))

    drift_rot = drift(deg(cfg.drift_rotation_deg))
    drift_trans = drift(cfg.drift_translation_mm * 1e-3)
    stds = np.array([deg(cfg.outer_error_deg), deg(cfg.outer_error_deg), cfg.insertion_error_mm * 1e-3,
                     deg(cfg.roll_error_deg), deg(cfg.wrist_error_deg), deg(cfg.wrist_error_deg),
                     deg(cfg.jaw_error_deg)])
    offsets = rng.standard_normal((max(n_arms, 1), 7)) * stds * s
    latency = rng.uniform(*cfg.latency_s) * s
    return KinematicsDeviation(hand_eye, drift_rot, drift_trans, offsets, cfg.cable_stretch * s, latency,
                               cfg.jitter_s * s)
