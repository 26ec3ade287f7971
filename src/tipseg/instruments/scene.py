"""A reference scene of two instruments in front of an endoscope, used by the render benchmark and tests."""

from __future__ import annotations

import numpy as np

from tipseg.geometry import PinholeCamera, Pose, default_endoscope_camera, look_at
from tipseg.instruments.builtin import builtin_model
from tipseg.instruments.kinematics import PSMJoints, forward_kinematics


def rcm_towards(rcm_position, target, up=(0.0, -1.0, 0.0)) -> Pose:
    """An RCM pose at ``rcm_position`` whose shaft axis (z) points at ``target``."""
    return look_at(rcm_position, target, up)


def insertion_to_reach(rcm: Pose, target) -> float:
    """The insertion joint value that puts the wrist-pitch axis at ``target`` along the RCM's z axis."""
    return float(np.linalg.norm(np.asarray(target) - rcm.position)) + 0.0156


def two_arm_scene(width: int = 1280, height: int = 960):
    """``(camera, camera_pose, [(model, part_poses, jaw), ...])``: a needle driver and Maryland forceps.

    The camera is the world origin looking along +z; the RCMs sit 7 cm to each side, 3 cm above and
    about 1 cm in front of the lens, the wrists about 6-7 cm in front of the lens, as in a typical da Vinci set-up.
    """
    camera: PinholeCamera = default_endoscope_camera(width, height)
    arms = []
    for model, rcm_pos, wrist, q in (
        ("large_needle_driver", (-0.075, -0.03, 0.01), (-0.016, 0.004, 0.062),
         {"roll": 1.2, "wrist_pitch": 0.45, "wrist_yaw": -0.5, "jaw": 0.6}),
        ("maryland_bipolar_forceps", (0.075, -0.035, 0.012), (0.018, 0.008, 0.066),
         {"roll": -1.4, "wrist_pitch": -0.35, "wrist_yaw": 0.55, "jaw": 0.35}),
    ):
        rcm = rcm_towards(rcm_pos, wrist)
        joints = PSMJoints(insertion=insertion_to_reach(rcm, wrist), **q)
        arms.append((builtin_model(model), forward_kinematics(joints, rcm), joints.jaw))
    return camera, Pose.identity(), arms
