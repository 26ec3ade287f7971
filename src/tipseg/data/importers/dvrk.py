"""dVRK joint logs -> a dataset in our format (``tipseg import dvrk SESSION.yaml --out DATASET``).

A session file names the frames, the camera and, per arm, the instrument, its joint log and where its
remote centre of motion (RCM) is in the camera frame (the hand-eye calibration)::

    procedure: knot_tying_1
    images: left/                       # the left frames (png/jpg), in name order
    timestamps: left/timestamps.csv     # file,timestamp_s (the log's clock), or: fps: 30 and start: <s>
    camera: camera.yaml                 # intrinsics (our camera.yaml)
    arms:
      psm1:
        instrument: large_needle_driver           # a built-in, or instruments/<type> beside the session
        joints: PSM1_measured_js.csv              # rostopic echo -p /PSM1/measured_js > PSM1_measured_js.csv
        # or a Cartesian tool-tip log (JIGSAWS, tipseg.data.importers.cartesian) instead of joints:
        # cartesian: Knot_Tying_B001.txt, block: slave_left, rotation_order: row, tooltip_offset_m: 0.0102
        jaw: PSM1_jaw_measured_js.csv             # optional: rostopic echo -p /PSM1/jaw/measured_js
        rcm: {x: 0.0, y: 0.0, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}   # z = the shaft at zero yaw/pitch

Joint logs: ``rostopic echo -p`` of a ``sensor_msgs/JointState`` (``%time``, ``field.header.stamp`` in ns,
``field.nameK``, ``field.positionK``; the dVRK's names ``outer_yaw, outer_pitch, outer_insertion,
outer_roll, outer_wrist_pitch, outer_wrist_yaw`` pick the columns, else the order is taken as that), or
a plain CSV ``timestamp_s,yaw,pitch,insertion,roll,wrist_pitch,wrist_yaw[,jaw]``. Radians and metres.

Part poses come from our forward kinematics (tipseg.instruments.kinematics, the dVRK chain) at every
joint sample, in the camera frame (camera.yaml gets ``kinematics_frame: camera``). The jaw is matched to
the nearest joint sample. Times are written relative to the first joint sample when the log's clock is
an epoch (> 1e8 s); frame timestamps in the same clock are shifted alike. Written by hand: the ROS bag
tools are not dependencies, and the conversion is a few lines of our own forward kinematics.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tipseg.errors import DataFormatError, TipsegError

DVRK_JOINT_NAMES = ("outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "outer_wrist_pitch",
                    "outer_wrist_yaw")
PLAIN_COLUMNS = ("timestamp_s", "yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw")
EPOCH_S = 1e8
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class JointLog:
    timestamps: np.ndarray  #: (N,) seconds, the log's clock
    joints: np.ndarray  #: (N, 6) yaw, pitch, insertion, roll, wrist pitch, wrist yaw
    jaw: np.ndarray | None = None  #: (N,) radians, from a plain log's jaw column
    path: Path = field(default_factory=Path)


def _floats(row: list[str], cols: list[int], path: Path, line: int) -> list[float]:
    try:
        return [float(row[c]) for c in cols]
    except (ValueError, IndexError):
        raise DataFormatError("not a number where a joint value belongs", f"{path}:{line}") from None


def read_joint_log(path: str | Path, n_joints: int = 6) -> JointLog:
    """A joint log in either layout of the module docstring (``n_joints`` = 1 for a jaw log)."""
    path = Path(path)
    if not path.is_file():
        raise TipsegError("no such joint log", path)
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2:
        raise DataFormatError("a joint log needs a header and at least one row", path)
    head = [h.strip() for h in rows[0]]
    times, values, jaw = [], [], []
    if head[0] == "%time":
        pos = [head.index(f"field.position{k}") for k in range(n_joints) if f"field.position{k}" in head]
        if len(pos) < n_joints:
            raise DataFormatError(f"expected field.position0..{n_joints - 1} (rostopic echo -p of a JointState)", path)
        stamp = head.index("field.header.stamp") if "field.header.stamp" in head else None
        names = [head.index(f"field.name{k}") for k in range(n_joints) if f"field.name{k}" in head]
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            order = list(range(n_joints))
            if n_joints == 6 and len(names) == 6 and all(row[c] in DVRK_JOINT_NAMES for c in names):
                order = [[row[c] for c in names].index(n) for n in DVRK_JOINT_NAMES]
            ns = _floats(row, [stamp if stamp is not None and float(row[stamp] or 0) > 0 else 0], path, line)[0]
            times.append(ns * 1e-9)
            vals = _floats(row, pos, path, line)
            values.append([vals[k] for k in order])
    elif head[: len(PLAIN_COLUMNS)] == list(PLAIN_COLUMNS) or (n_joints == 1 and head[:2] == ["timestamp_s", "jaw"]):
        cols = list(range(1, n_joints + 1))
        has_jaw = n_joints == 6 and "jaw" in head
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            times.append(_floats(row, [0], path, line)[0])
            values.append(_floats(row, cols, path, line))
            if has_jaw:
                jaw.append(_floats(row, [head.index("jaw")], path, line)[0])
    else:
        want = ",".join(PLAIN_COLUMNS) + "[,jaw]" if n_joints == 6 else "timestamp_s,jaw"
        raise DataFormatError(f"unknown joint-log layout (header {','.join(head[:4])},...); accepted: rostopic echo -p "
                              f"of a sensor_msgs/JointState (%time,field.header...), or {want}", path)
    t = np.asarray(times)
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, values = t[order], [values[i] for i in order]
        jaw = [jaw[i] for i in order] if jaw else jaw
    q = np.asarray(values, dtype=np.float64)
    if n_joints == 6 and np.nanmax(np.abs(q[:, 2])) > 1.0:
        raise DataFormatError(f"insertion up to {np.nanmax(np.abs(q[:, 2])):g}: more than 1 m, millimetres? "
                              "(the dVRK logs metres and radians)", path)
    if np.nanmax(np.abs(np.delete(q, 2, axis=1) if n_joints == 6 else q)) > 2 * np.pi:
        raise DataFormatError("joint angles beyond 2 pi: degrees? (the dVRK logs radians)", path)
    return JointLog(t, q, np.asarray(jaw) if jaw else None, path)


def _pose(d, where) -> object:
    from tipseg.geometry import Pose

    keys = ("x", "y", "z", "qx", "qy", "qz", "qw")
    if not isinstance(d, dict) or sorted(d) != sorted(keys):
        raise TipsegError(f"rcm: expected {{{', '.join(keys)}}} (the RCM in the camera frame, metres)", where)
    return Pose([float(d[k]) for k in keys[:3]], [float(d[k]) for k in keys[3:]])


def _frame_times(session: dict, images: list[Path], base: Path) -> np.ndarray:
    if "timestamps" in session:
        path = base / session["timestamps"]
        if not path.is_file():
            raise TipsegError("no such timestamps file", path)
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        table = {r[0]: float(r[1]) for r in rows[1:] if len(r) >= 2}
        missing = [p.name for p in images if p.name not in table]
        if missing:
            raise DataFormatError(f"no timestamp for {missing[0]} (file,timestamp_s per image)", path)
        return np.array([table[p.name] for p in images])
    if "fps" in session:
        return float(session.get("start", 0.0)) + np.arange(len(images)) / float(session["fps"])
    raise TipsegError("the session needs timestamps: (file,timestamp_s) or fps: (and start:)", base)


def import_dvrk(session_file: str | Path, out: str | Path, overwrite: bool = False, progress: bool | None = None) -> dict:
    """Write the dVRK session of the module docstring as a dataset at ``out``; returns a summary."""
    import cv2
    import yaml

    from tipseg.data.format import DatasetWriter, read_camera_yaml
    from tipseg.data.problems import strict
    from tipseg.instruments import BUILTIN_MODELS, PSMJoints, forward_kinematics
    from tipseg.progress import track

    session_file = Path(session_file)
    if not session_file.is_file():
        raise TipsegError("no such session file (see docs/importers.md for its fields)", session_file)
    base = session_file.parent
    s = yaml.safe_load(session_file.read_text()) or {}
    need = [k for k in ("procedure", "images", "camera", "arms") if k not in s]
    if need:
        raise TipsegError(f"missing field(s) {', '.join(need)} (fields: procedure, images, timestamps or fps, "
                          "camera, arms)", session_file)
    cam = read_camera_yaml(base / s["camera"], strict())[0]
    folder = base / s["images"]
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not images:
        raise TipsegError("no .png/.jpg frames here", folder)
    frame_t = _frame_times(s, images, base)
    specs, logs, residuals = {}, {}, {}
    for arm, a in (s["arms"] or {}).items():
        inst = str(a.get("instrument", ""))
        specs[inst] = f"builtin:{inst}" if inst in BUILTIN_MODELS else f"instruments/{inst}"
        if "cartesian" in a:  # a JIGSAWS-style tool-tip log: joints by inverse kinematics
            from tipseg.data.importers.cartesian import TOOLTIP_OFFSET_M, joints_from_tool_tip, read_jigsaws

            path = base / a["cartesian"]
            pos, rot, grip = read_jigsaws(path, a.get("block", "slave_left"), a.get("rotation_order", "row"))
            rcm = _pose(a.get("rcm"), f"{session_file} (arms.{arm}.rcm)")
            q, res = joints_from_tool_tip(pos, rot, rcm, float(a.get("tooltip_offset_m", TOOLTIP_OFFSET_M)), str(path))
            rate = float(a.get("rate_hz", 30.0))
            log = JointLog(float(a.get("start", 0.0)) + np.arange(len(q)) / rate, q, None, path)
            residuals[arm] = {"mm_max": round(float(res[:, 0].max()), 4), "deg_max": round(float(res[:, 1].max()), 4)}
            logs[arm] = (inst, log, grip, rcm)
            continue
        log = read_joint_log(base / a["joints"])
        jaw = log.jaw
        if a.get("jaw"):
            jlog = read_joint_log(base / a["jaw"], n_joints=1)
            idx = np.clip(np.searchsorted(jlog.timestamps, log.timestamps), 0, len(jlog.timestamps) - 1)
            jaw = jlog.joints[idx, 0]
        logs[arm] = (inst, log, jaw, _pose(a.get("rcm"), f"{session_file} (arms.{arm}.rcm)"))
    if not logs:
        raise TipsegError("arms: give at least one arm", session_file)
    t0 = min(log.timestamps[0] for _, log, _, _ in logs.values())
    shift = t0 if t0 > EPOCH_S else 0.0
    frame_t = frame_t - (shift if frame_t[0] > EPOCH_S else 0.0)
    with DatasetWriter(out, s["procedure"], specs, overwrite=overwrite,
                       meta={"imported_from": "dvrk", "session": str(session_file.resolve()), "clock_offset_s": float(shift)}) as w:
        for inst in list(specs):
            if not specs[inst].startswith("builtin:"):
                w.add_instrument(inst, base / specs[inst])
        pw = w.procedure(s["procedure"], cam, kinematics_in_camera_frame=True)
        n_rows = 0
        for arm, (inst, log, jaw, rcm) in logs.items():
            for k, t in enumerate(log.timestamps):
                q = log.joints[k]
                j = float(jaw[k]) if jaw is not None else None
                poses = forward_kinematics(PSMJoints(*map(float, q), jaw=j if j is not None else 0.3), rcm)
                for part in ("base", "wrist", "tip"):
                    pw.add_kinematics(float(t - shift), arm, inst, part, poses[part], j if part == "tip" else None)
                n_rows += 1
        for k, path in enumerate(track(images, f"import {s['procedure']}", enabled=progress)):
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise DataFormatError("cannot read this image", path)
            pw.add_frame(k, float(frame_t[k]), cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return {"procedure": s["procedure"], "frames": len(images), "arms": list(logs), "row_sets": n_rows,
            "clock_offset_s": float(shift), "ik_residual": residuals}
