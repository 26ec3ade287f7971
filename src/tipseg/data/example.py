"""A tiny, valid dataset written through :class:`~tipseg.data.DatasetWriter`, for tests and docs.

The geometry is plausible rather than exact: the endoscope sits at the world origin looking along +z
(OpenCV axes); each arm's shaft comes in from the side so that its part frames (z along the shaft,
the wrist 9.1 mm beyond the base frame, the jaws 10 mm long) lie 8-12 cm in front of the camera.
Labels are drawn by projecting those points (shaft, wrist, two jaws), so they roughly match a
rendering of the kinematics; images are noise with the labelled pixels tinted.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.data.writer import DatasetWriter, ProcedureWriter
from tipseg.geometry import PinholeCamera, Pose, default_endoscope_camera

EXAMPLE_INSTRUMENTS = {"large_needle_driver": "builtin:large_needle_driver",
                       "maryland_bipolar_forceps": "builtin:maryland_bipolar_forceps"}
_ARMS = (("psm1", "large_needle_driver", -1.0), ("psm2", "maryland_bipolar_forceps", 1.0))


_WRIST_IN_BASE = Rotation.from_matrix([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
_TIP_IN_BASE = Rotation.from_matrix(np.diag([-1.0, -1.0, 1.0]))


def _arm_parts(side: float, t: float) -> tuple[dict[str, Pose], float]:
    """Part poses of one arm at time t (camera at the origin looking along +z)."""
    tip_target = np.array([0.012 * side + 0.004 * np.sin(t), 0.006 * np.cos(0.7 * t), 0.10 + 0.01 * np.sin(0.5 * t)])
    shaft = np.array([-side * 0.8, -0.3, 0.5])
    shaft /= np.linalg.norm(shaft)  # direction of the shaft towards the tip
    z = shaft
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1))
    base_pos = tip_target - 0.0091 * z
    roll = Rotation.from_rotvec(z * 0.3 * np.sin(t))
    # wrist and tip frames of the dVRK chain at zero wrist angles (tipseg.instruments.kinematics): the
    # wrist frame's z is the pitch axis, across the shaft; the tip frame is the base's rolled by 180 degrees
    parts = {"base": Pose.from_rotation(roll * R, base_pos),
             "wrist": Pose.from_rotation(roll * R * _WRIST_IN_BASE, base_pos),
             "tip": Pose.from_rotation(roll * R * _TIP_IN_BASE, tip_target)}
    return parts, float(0.4 + 0.3 * np.sin(t))


def _draw(camera: PinholeCamera, arms: list[tuple[int, dict[str, Pose], float]], rng) -> tuple[np.ndarray, ...]:
    H, W = camera.height, camera.width
    labels = np.zeros((H, W), np.uint8)
    instances = np.full((H, W), -1, np.int64)
    px_per_m = camera.fx / 0.1
    for idx, parts, jaw in arms:
        z = parts["base"].rotation.apply([0.0, 0.0, 1.0])
        x = parts["tip"].rotation.apply([1.0, 0.0, 0.0])
        base, tip = parts["base"].position, parts["tip"].position
        pts = {"far": base - 0.15 * z, "base": base - 0.004 * z, "wrist": tip, "tip_a": tip + 0.010 * z + 0.004 * jaw * x,
               "tip_b": tip + 0.010 * z - 0.004 * jaw * x}
        uv = {k: tuple(round(c) for c in camera.project(v[None])[0][0]) for k, v in pts.items()}
        for lid, a, b, width_m in ((1, "far", "base", 0.008), (2, "base", "wrist", 0.007), (3, "wrist", "tip_a", 0.0025),
                                   (3, "wrist", "tip_b", 0.0025)):
            m = np.zeros((H, W), np.uint8)
            cv2.line(m, uv[a], uv[b], 1, max(1, int(width_m * px_per_m)))
            labels[m > 0] = lid
            instances[m > 0] = idx
    rgb = rng.integers(0, 60, (H, W, 3), dtype=np.uint8) + np.array([120, 40, 40], np.uint8)
    rgb[labels > 0] = (rgb[labels > 0] // 2 + np.array([90, 90, 100], np.uint8))
    return rgb, labels, instances


def write_example_procedure(pw: ProcedureWriter, n_frames: int = 4, kinematics_hz: float = 5.0,
                            frame_hz: float = 2.0, seed: int = 0, stereo: bool = True) -> None:
    """Kinematics at ``kinematics_hz`` covering all frames, and ``n_frames`` labelled frames at ``frame_hz``."""
    rng = np.random.default_rng(seed)
    cam = pw.camera_left
    duration = (n_frames - 1) / frame_hz
    n_kin = int(np.ceil(duration * kinematics_hz)) + 2
    for k in range(n_kin):
        t = k / kinematics_hz
        pw.add_kinematics(t, "camera", "endoscope", "camera", Pose.identity())
        for arm, itype, side in _ARMS:
            parts, jaw = _arm_parts(side, t)
            for name, pose in parts.items():
                pw.add_kinematics(t, arm, itype, name, pose, jaw if name == "tip" else None)
    for f in range(n_frames):
        t = f / frame_hz + 0.03
        arms = [(i, *_arm_parts(side, t)) for i, (_, _, side) in enumerate(_ARMS)]
        rgb, labels, instances = _draw(cam, arms, rng)
        pw.add_frame(f, t, rgb, rgb[:, ::-1].copy() if stereo else None, labels, instances)


def write_example_dataset(root: str | Path, procedures=("porcine_distal_gastrectomy", "cadaver_tme"), n_frames: int = 4,
                          width: int = 160, height: int = 120, overwrite: bool = False, seed: int = 0) -> Path:
    """Write a small valid dataset (two arms with different instruments, stereo, labels and masks)."""
    cam = default_endoscope_camera(width, height, fov_deg=70.0)
    with DatasetWriter(root, name="example", instruments=EXAMPLE_INSTRUMENTS, overwrite=overwrite,
                       meta={"generator": "tipseg.data.example", "seed": seed}) as dw:
        for i, name in enumerate(procedures):
            pw = dw.procedure(name, camera_left=cam, camera_right=cam, T_left_right=Pose((0.005, 0.0, 0.0)))
            write_example_procedure(pw, n_frames=n_frames, seed=seed + i)
            pw.close()
    return Path(root)
