"""Cartesian tool-tip logs (JIGSAWS) -> joint values by inverse kinematics of the instrument's chain.

A JIGSAWS kinematics file (``kinematics/AllGestures/<Task>_<trial>.txt``) has 76 numbers per row at 30 Hz,
four blocks of 19: master left, master right, slave (PSM) left, slave right. Each block: tool-tip position
(3, metres), rotation matrix (9, row-major: R11 R12 R13 R21 ...), linear velocity (3), angular velocity (3)
and the gripper angle (1, radians). There are no timestamps: row k is at k / rate.

The tool tip lies ``tooltip_offset_m`` (the dVRK large needle driver's 10.2 mm) beyond our tip frame's
origin, the jaw hinge, along the jaws (z). Its rotation is our tip frame's (the dVRK tool-tip rotation).
Given the arm's remote centre of motion (RCM), the joints (outer yaw, pitch, insertion, roll, wrist pitch,
wrist yaw) are fitted by ``scipy.optimize.least_squares`` so that our forward kinematics reproduces the
hinge pose, warm-started from the previous row; the residual (mm, degrees) is reported per arm, and rows
the chain cannot reach (residual above 1 mm or 2 degrees) are an error naming the line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tipseg.errors import DataFormatError, TipsegError

JIGSAWS_BLOCKS = {"master_left": 0, "master_right": 19, "slave_left": 38, "slave_right": 57}
TOOLTIP_OFFSET_M = 0.0102
MAX_RESIDUAL_MM, MAX_RESIDUAL_DEG = 1.0, 2.0


def read_jigsaws(path: str | Path, block: str, rotation_order: str = "row") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(positions (N, 3), rotations (N, 3, 3), gripper (N,))`` of one block of a JIGSAWS kinematics file."""
    path = Path(path)
    if block not in JIGSAWS_BLOCKS:
        raise TipsegError(f"unknown JIGSAWS block {block!r}; choose {', '.join(JIGSAWS_BLOCKS)}")
    if not path.is_file():
        raise TipsegError("no such kinematics file", path)
    rows, lines = [], []
    try:
        text_all = path.read_text()
    except UnicodeDecodeError:
        raise DataFormatError("not a text file (a JIGSAWS kinematics file is 76 numbers per line)", path) from None
    for line, text in enumerate(text_all.splitlines(), start=1):
        if not text.strip():
            continue
        vals = text.split()
        if len(vals) != 76:
            raise DataFormatError(f"{len(vals)} numbers; a JIGSAWS kinematics row has 76 (4 blocks of 19: master "
                                  "left/right, slave left/right)", f"{path}:{line}")
        try:
            rows.append([float(v) for v in vals])
        except ValueError:
            raise DataFormatError("not a number", f"{path}:{line}") from None
        lines.append(line)
    if not rows:
        raise DataFormatError("no rows", path)
    a = np.asarray(rows)[:, JIGSAWS_BLOCKS[block]: JIGSAWS_BLOCKS[block] + 19]
    bad = np.argwhere(~np.isfinite(a))
    if len(bad):
        k, c = bad[0]
        raise DataFormatError(f"block {block}: column {JIGSAWS_BLOCKS[block] + c + 1} is {a[k, c]} ({len(bad)} "
                              f"non-finite number(s) in {len(np.unique(bad[:, 0]))} row(s))", f"{path}:{lines[k]}")
    R = a[:, 3:12].reshape(-1, 3, 3)
    if rotation_order == "column":
        R = R.transpose(0, 2, 1)
    elif rotation_order != "row":
        raise TipsegError(f"rotation_order {rotation_order!r}: row or column")
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((err > 1e-2) | (np.linalg.det(R) < 0.9))
    if len(bad):
        raise DataFormatError(f"block {block}: the 9 rotation numbers are not a rotation matrix (|R R^T - I| = "
                              f"{err[bad[0]]:.3g}); a wrong block or column offset?", f"{path}:{lines[bad[0]]}")
    return a[:, 0:3], R, a[:, 18]


def joints_from_tool_tip(positions: np.ndarray, rotations: np.ndarray, rcm, tooltip_offset_m: float = TOOLTIP_OFFSET_M,
                         where: str = "", progress: bool | None = None, description: str = "inverse kinematics"
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``(joints (N, 6), residual (N, 2) in mm and degrees)``: inverse kinematics of each tool-tip pose.

    Of the roll's two branches the one with the lower residual wins; where both reach the pose (below
    1e-6 mm and degrees), the one with fewer joints outside :data:`~tipseg.instruments.kinematics.JOINT_LIMITS`.
    Revolute joints come back wrapped into (-pi, pi]. ``progress``: a bar on stderr (on a terminal by default).
    """
    from tipseg.instruments import PSMJoints, forward_kinematics
    from tipseg.instruments.kinematics import outside_joint_limits, wrap_angles
    from tipseg.progress import track

    hinge = positions - tooltip_offset_m * rotations[:, :, 2]
    q = np.array([0.0, 0.0, float(np.linalg.norm(hinge[0] - rcm.position)) + 0.0156 - 0.0091, 0.0, 0.0, 0.0])
    out, res = np.zeros((len(hinge), 6)), np.zeros((len(hinge), 2))
    for k in track(range(len(hinge)), description, total=len(hinge), enabled=progress):
        target_r = Rotation.from_matrix(rotations[k])

        def residual(x, target_r=target_r, target_p=hinge[k]):
            tip = forward_kinematics(PSMJoints(*x), rcm)["tip"]
            dr = (tip.rotation * target_r.inv()).as_rotvec()
            return np.concatenate([1000.0 * (tip.position - target_p), 10.0 * dr])

        def rank(fit):  # lower residual first; between exact fits, fewer joints outside the limits
            exact = fit.cost < 1e-12
            return (not exact, int(outside_joint_limits(wrap_angles(fit.x[None]))[0].sum()) if exact else 0, fit.cost)

        fits = [least_squares(residual, start, method="lm", xtol=1e-12, ftol=1e-12)
                for start in (q, q + np.array([0.0, 0.0, 0.0, np.pi, 0.0, 0.0]))]  # the roll's two branches
        best = min(fits, key=rank)
        r = residual(best.x)
        res[k] = [float(np.linalg.norm(r[:3])), float(np.rad2deg(np.linalg.norm(r[3:]) / 10.0))]
        if not np.all(np.isfinite(res[k])) or res[k, 0] > MAX_RESIDUAL_MM or res[k, 1] > MAX_RESIDUAL_DEG:
            raise DataFormatError(f"the chain cannot reach this tool-tip pose from the RCM (residual {res[k, 0]:.2f} mm, "
                                  f"{res[k, 1]:.2f} degrees): a wrong RCM, block, rotation order or tool-tip offset?",
                                  f"{where}:{k + 1}" if where else "")
        out[k] = q = best.x
    return wrap_angles(out), res
