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
from tipseg.parts import PARTS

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


def _warn_default(message: str) -> None:
    import warnings

    warnings.warn(message, stacklevel=3)


def read_joint_log(path: str | Path, n_joints: int = 6, warn=None) -> JointLog:
    """A joint log in either layout of the module docstring (``n_joints`` = 1 for a jaw log).

    Checked: every row has the header's number of fields and finite numbers (else an error naming the
    line); rows out of time order are sorted, and rows repeating a timestamp with the same values are
    dropped, each with a warning (``warn``, default :func:`warnings.warn`); a repeated timestamp with other
    values is an error naming both lines."""
    warn = warn or _warn_default
    path = Path(path)
    if not path.is_file():
        raise TipsegError("no such joint log", path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise DataFormatError(f"not a CSV text file ({type(err).__name__})", path) from None
    if len(rows) < 2:
        raise DataFormatError("a joint log needs a header and at least one row", path)
    head = [h.strip() for h in rows[0]]
    times, values, jaw, lines = [], [], [], []

    def check_width(row, line):
        if len(row) != len(head):
            raise DataFormatError(f"{len(row)} fields but the header has {len(head)} (a truncated or shifted row?)",
                                  f"{path}:{line}")

    if head[0] == "%time":
        pos = [head.index(f"field.position{k}") for k in range(n_joints) if f"field.position{k}" in head]
        if len(pos) < n_joints:
            raise DataFormatError(f"expected field.position0..{n_joints - 1} (rostopic echo -p of a JointState)", path)
        stamp = head.index("field.header.stamp") if "field.header.stamp" in head else None
        names = [head.index(f"field.name{k}") for k in range(n_joints) if f"field.name{k}" in head]
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            check_width(row, line)
            order = list(range(n_joints))
            if n_joints == 6 and len(names) == 6 and all(row[c] in DVRK_JOINT_NAMES for c in names):
                order = [[row[c] for c in names].index(n) for n in DVRK_JOINT_NAMES]
            header_ns = _floats(row, [stamp], path, line)[0] if stamp is not None and row[stamp].strip() else 0.0
            ns = header_ns if header_ns > 0 else _floats(row, [0], path, line)[0]
            times.append(ns * 1e-9)
            vals = _floats(row, pos, path, line)
            values.append([vals[k] for k in order])
            lines.append(line)
    elif head[: len(PLAIN_COLUMNS)] == list(PLAIN_COLUMNS) or (n_joints == 1 and head[:2] == ["timestamp_s", "jaw"]):
        cols = list(range(1, n_joints + 1))
        has_jaw = n_joints == 6 and "jaw" in head
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            check_width(row, line)
            times.append(_floats(row, [0], path, line)[0])
            values.append(_floats(row, cols, path, line))
            if has_jaw:
                jaw.append(_floats(row, [head.index("jaw")], path, line)[0])
            lines.append(line)
    else:
        want = ",".join(PLAIN_COLUMNS) + "[,jaw]" if n_joints == 6 else "timestamp_s,jaw"
        raise DataFormatError(f"unknown joint-log layout (header {','.join(head[:4])},...); accepted: rostopic echo -p "
                              f"of a sensor_msgs/JointState (%time,field.header...), or {want}", path)
    if not times:
        raise DataFormatError("a joint log needs a header and at least one row", path)
    t = np.asarray(times, dtype=np.float64)
    q = np.asarray(values, dtype=np.float64)
    j = np.asarray(jaw, dtype=np.float64) if jaw else None
    ln = np.asarray(lines)
    every = np.column_stack([t, q] + ([j] if j is not None else []))
    bad = np.argwhere(~np.isfinite(every))
    if len(bad):
        k, c = bad[0]
        what = "the timestamp" if c == 0 else ("the jaw" if c > q.shape[1] else f"joint {c}")
        raise DataFormatError(f"{what} is {every[k, c]} ({len(np.unique(bad[:, 0]))} row(s) with NaN or inf)",
                              f"{path}:{ln[k]}")
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        n_back = int((np.diff(t) < 0).sum())
        warn(f"{path}: {n_back} row(s) go back in time (first at line {ln[1:][np.diff(t) < 0][0]}): sorted by "
             "timestamp")
        t, q, ln = t[order], q[order], ln[order]
        j = j[order] if j is not None else None
    dup = np.flatnonzero(np.diff(t) == 0)
    if len(dup):
        rows_now = np.column_stack([q] + ([j] if j is not None else []))
        differ = [k for k in dup if not np.array_equal(rows_now[k], rows_now[k + 1])]
        if differ:
            k = differ[0]
            raise DataFormatError(f"timestamp {float(t[k])!r} repeats with other joint values (lines {ln[k]} and {ln[k + 1]}; "
                                  f"{len(differ)} such pair(s)): which one holds?", path)
        keep = np.ones(len(t), bool)
        keep[dup + 1] = False
        warn(f"{path}: {len(dup)} row(s) repeat the previous row (same timestamp and values, first at line "
             f"{ln[dup[0] + 1]}): dropped")
        t, q, ln = t[keep], q[keep], ln[keep]
        j = j[keep] if j is not None else None
    if n_joints == 6 and np.nanmax(np.abs(q[:, 2])) > 1.0:
        raise DataFormatError(f"insertion up to {np.nanmax(np.abs(q[:, 2])):g}: more than 1 m, millimetres? "
                              "(the dVRK logs metres and radians)", path)
    if np.nanmax(np.abs(np.delete(q, 2, axis=1) if n_joints == 6 else q)) > 2 * np.pi:
        raise DataFormatError("joint angles beyond 2 pi: degrees? (the dVRK logs radians)", path)
    return JointLog(t, q, j, path)


def _pose(d, where) -> object:
    from tipseg.geometry import Pose

    keys = ("x", "y", "z", "qx", "qy", "qz", "qw")
    if d is None or d == "unknown":
        raise TipsegError("rcm: not given. tipseg cannot import a log without the arm's remote centre of motion, and "
                          "will not guess one: any guess reproduces the log with a 0.0 mm inverse kinematics residual. "
                          "Give your best estimate (the port's position in the camera frame), then check it with "
                          "tipseg calibrate OUT -p PROCEDURE: its RCM check flags arms whose pivots disagree with "
                          "the images (docs/correction.md)", where)
    if not isinstance(d, dict) or sorted(d) != sorted(keys):
        raise TipsegError(f"rcm: expected {{{', '.join(keys)}}} (the RCM in the camera frame, or in the robot frame "
                          "when camera.yaml gives the camera's pose; metres)", where)
    try:
        return Pose([float(d[k]) for k in keys[:3]], [float(d[k]) for k in keys[3:]])
    except (TypeError, ValueError, TipsegError) as err:
        raise TipsegError(f"rcm: {getattr(err, 'problem', err)}", where) from None


def _frame_times(session: dict, images: list[Path], base: Path) -> np.ndarray:
    if "timestamps" in session:
        path = base / str(session["timestamps"])
        if not path.is_file():
            raise TipsegError("no such timestamps file", path)
        with path.open(newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
        table = {}
        for line, r in enumerate(rows[1:], start=2):
            if len(r) >= 2:
                try:
                    table[r[0]] = float(r[1])
                except ValueError:
                    raise DataFormatError(f"timestamp {r[1]!r} is not a number", f"{path}:{line}") from None
        missing = [p.name for p in images if p.name not in table]
        if missing:
            raise DataFormatError(f"no timestamp for {missing[0]} (file,timestamp_s per image)", path)
        t = np.array([table[p.name] for p in images])
        if not np.all(np.isfinite(t)):
            raise DataFormatError(f"timestamp of {images[int(np.flatnonzero(~np.isfinite(t))[0])].name} is not finite", path)
        return t
    if "fps" in session:
        try:
            fps, start = float(session["fps"]), float(session.get("start", 0.0))
        except (TypeError, ValueError):
            raise TipsegError("fps and start must be numbers", base) from None
        if not (fps > 0 and np.isfinite(fps) and np.isfinite(start)):
            raise TipsegError(f"fps must be a positive number, got {session['fps']!r}", base)
        return start + np.arange(len(images)) / fps
    raise TipsegError("the session needs timestamps: (file,timestamp_s) or fps: (and start:)", base)


def _load_session(session_file: Path) -> dict:
    """The session YAML, read with ``yaml.safe_load`` (a python tag is refused, never run), its shape checked."""
    import yaml

    try:
        s = yaml.safe_load(session_file.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise TipsegError("not a UTF-8 text file (a session YAML)", session_file) from None
    except yaml.YAMLError as err:
        raise TipsegError(f"not valid YAML or a tag tipseg does not read ({' '.join(str(err).split())})",
                          session_file) from None
    s = s or {}
    if not isinstance(s, dict):
        raise TipsegError("expected a mapping of fields (see docs/importers.md)", session_file)
    need = [k for k in ("procedure", "images", "camera", "arms") if k not in s]
    if need:
        raise TipsegError(f"missing field(s) {', '.join(need)} (fields: procedure, images, timestamps or fps, "
                          "camera, arms)", session_file)
    if not isinstance(s["arms"], dict) or not all(isinstance(a, dict) for a in s["arms"].values()):
        raise TipsegError("arms: expected a mapping of arm name -> {instrument, joints or cartesian, rcm, ...}",
                          session_file)
    for arm, a in s["arms"].items():
        if ("joints" in a) == ("cartesian" in a):
            raise TipsegError(f"arms.{arm}: give one of joints: (a joint log) or cartesian: (a tool-tip log)",
                              session_file)
        if a.get("joint_limits", "check") not in ("check", "warn"):
            raise TipsegError(f"arms.{arm}.joint_limits: {a['joint_limits']!r}; check (default) or warn", session_file)
    return s


def _camera_frame(path: Path):
    """``(intrinsics, camera pose in the log's frame | None)``: None = the log is in the camera frame."""
    from tipseg.data.format import read_camera_yaml, read_static_camera
    from tipseg.data.problems import strict

    if not path.is_file():
        raise TipsegError("no such camera.yaml", path)
    cam = read_camera_yaml(path, strict())[0]
    static = read_static_camera(path, strict())
    frame = _yaml_mapping(path).get("kinematics_frame")
    if frame == "world" and static is None:
        raise TipsegError("kinematics_frame: world needs the camera's pose in that frame (pose: {x, y, z, qx, qy, qz, "
                          "qw}) to import a robot-frame log", path)
    if frame == "camera" or static is None:
        return cam, None
    return cam, static


def _yaml_mapping(path: Path) -> dict:
    import yaml

    try:
        d = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as err:
        raise TipsegError(f"not valid YAML ({' '.join(str(err).split())})", path) from None
    return d if isinstance(d, dict) else {}


def joint_limit_report(q: np.ndarray) -> dict:
    """``{"rows": N, "rows_outside": n, "per_joint": {joint: rows outside}}`` against the LND's JOINT_LIMITS."""
    from tipseg.instruments.kinematics import JOINT_NAMES, outside_joint_limits

    out = outside_joint_limits(q)
    return {"rows": len(q), "rows_outside": int(out.any(axis=1).sum()),
            "per_joint": {n: int(c) for n, c in zip(JOINT_NAMES, out.sum(axis=0)) if c}}


#: More than this fraction of a log's rows outside the joint limits: refused (unless joint_limits: warn).
MOST_ROWS = 0.5


def _check_limits(arm: str, report: dict, mode: str, where: Path, session_file: Path, warn) -> None:
    n, bad = report["rows"], report["rows_outside"]
    if not bad:
        return
    from tipseg.instruments.kinematics import JOINT_LIMITS

    detail = ", ".join(f"{j} {c} (limits {np.rad2deg(JOINT_LIMITS[j][0]):.0f}..{np.rad2deg(JOINT_LIMITS[j][1]):.0f} deg)"
                       if j != "insertion" else f"{j} {c} (limits 0..240 mm)" for j, c in report["per_joint"].items())
    msg = (f"arm {arm}: {bad} of {n} rows put joints outside the dVRK large needle driver's limits: {detail}")
    if bad > MOST_ROWS * n and mode == "check":
        raise DataFormatError(f"{msg}. Most rows outside means a wrong RCM or hand-eye calibration (arms.{arm}.rcm in "
                              f"{session_file.name}), block or frame: calibrate and retry (docs/importers.md, joint "
                              f"limits), or set arms.{arm}.joint_limits: warn to import anyway", where)
    warn(msg + ("; MOST ROWS: check the RCM / hand-eye calibration (imported anyway: joint_limits: warn)"
                if bad > MOST_ROWS * n else ""))


def _check_target(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise TipsegError("exists and is not a folder", out)
    if any(out.iterdir()):
        if not (out / "dataset.yaml").is_file():
            raise TipsegError("folder is not empty and holds no dataset.yaml; refusing to replace it", out)
        if not overwrite:
            raise TipsegError("a dataset already exists here (use overwrite=True / --overwrite to replace it)", out)


def _validated_move(staging: Path, out: Path, overwrite: bool) -> None:
    """Validate the dataset written at ``staging``; move it to ``out`` if it passes, else refuse naming the
    problems (nothing is left at ``out``)."""
    import shutil
    import uuid

    from tipseg.data.validate import validate_dataset

    report = validate_dataset(staging)
    if not report.ok:
        probs = [str(p).replace(str(staging), str(out)) for p in report.problems]
        shown = "; ".join(probs[:6]) + (f"; ... and {len(probs) - 6} more" if len(probs) > 6 else "")
        raise DataFormatError(f"the imported dataset does not validate ({len(probs)} problem(s)), so it was not "
                              f"written: {shown}", out)
    _check_target(out, overwrite)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        out.rename(old)
    try:
        staging.rename(out)
    except OSError:
        if old is not None:
            old.rename(out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def import_dvrk(session_file: str | Path, out: str | Path, overwrite: bool = False, progress: bool | None = None,
                warn=None) -> dict:
    """Write the dVRK session of the module docstring as a dataset at ``out``; returns a summary.

    The dataset is written beside ``out``, validated (``tipseg validate``'s checks) and only then moved to
    ``out``; one that does not validate is an error naming its problems. ``warn``: called with each warning
    (default :func:`warnings.warn`); the summary's ``warnings`` lists them too."""
    import os
    import shutil
    import uuid

    import cv2

    from tipseg.data.writer import DatasetWriter
    from tipseg.instruments import BUILTIN_MODELS, PSMJoints, forward_kinematics
    from tipseg.progress import track

    notes: list[str] = []

    def say(msg: str) -> None:
        notes.append(msg)
        (warn or _warn_default)(msg)

    session_file, out = Path(session_file), Path(out)
    if not session_file.is_file():
        raise TipsegError("no such session file (see docs/importers.md for its fields)", session_file)
    base = session_file.parent
    s = _load_session(session_file)
    _check_target(out, overwrite)
    cam, camera_pose = _camera_frame(base / str(s["camera"]))
    folder = base / str(s["images"])
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not images:
        raise TipsegError("no .png/.jpg frames here", folder)
    frame_t = _frame_times(s, images, base)
    specs, logs, residuals, limits = {}, {}, {}, {}
    for arm, a in s["arms"].items():
        inst = str(a.get("instrument", ""))
        specs[inst] = f"builtin:{inst}" if inst in BUILTIN_MODELS else f"instruments/{inst}"
        rcm = _pose(a.get("rcm"), f"{session_file} (arms.{arm}.rcm)")
        if "cartesian" in a:  # a JIGSAWS-style tool-tip log: joints by inverse kinematics
            from tipseg.data.importers.cartesian import TOOLTIP_OFFSET_M, joints_from_tool_tip, read_jigsaws

            path = base / str(a["cartesian"])
            try:
                rate, start = float(a.get("rate_hz", 30.0)), float(a.get("start", 0.0))
                offset = float(a.get("tooltip_offset_m", TOOLTIP_OFFSET_M))
            except (TypeError, ValueError):
                raise TipsegError(f"arms.{arm}: rate_hz, start and tooltip_offset_m must be numbers", session_file) from None
            if not (rate > 0 and np.isfinite(rate) and np.isfinite(start) and np.isfinite(offset)):
                raise TipsegError(f"arms.{arm}.rate_hz must be a positive number, got {a.get('rate_hz')!r}", session_file)
            pos, rot, grip = read_jigsaws(path, a.get("block", "slave_left"), a.get("rotation_order", "row"))
            q, res = joints_from_tool_tip(pos, rot, rcm, offset, str(path), progress=progress,
                                          description=f"inverse kinematics {arm}")
            log = JointLog(start + np.arange(len(q)) / rate, q, None, path)
            residuals[arm] = {"mm_max": round(float(res[:, 0].max()), 4), "deg_max": round(float(res[:, 1].max()), 4)}
            jaw = grip if a.get("gripper_as_jaw", True) else None
        else:
            log = read_joint_log(base / str(a["joints"]), warn=say)
            jaw = log.jaw
            if a.get("jaw"):
                jlog = read_joint_log(base / str(a["jaw"]), n_joints=1, warn=say)
                idx = np.clip(np.searchsorted(jlog.timestamps, log.timestamps), 0, len(jlog.timestamps) - 1)
                jaw = jlog.joints[idx, 0]
        limits[arm] = joint_limit_report(log.joints)
        _check_limits(arm, limits[arm], a.get("joint_limits", "check"), log.path, session_file, say)
        logs[arm] = (inst, log, jaw, rcm)
    if not logs:
        raise TipsegError("arms: give at least one arm", session_file)
    kinds = {"cartesian" in a for a in s["arms"].values()}
    source = "jigsaws" if kinds == {True} else "dvrk" if kinds == {False} else "dvrk+jigsaws"
    t0 = min(log.timestamps[0] for _, log, _, _ in logs.values())
    shift = t0 if t0 > EPOCH_S else 0.0
    frame_t = frame_t - (shift if frame_t[0] > EPOCH_S else 0.0)
    meta = {"imported_from": source, "session": str(session_file.resolve()), "clock_offset_s": float(shift),
            "kinematics_frame": "camera" if camera_pose is None else "world (the log's frame; camera pose from "
                                                                     "camera.yaml)"}
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.import-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    n_rows = 0
    try:
        with DatasetWriter(staging, s["procedure"], specs, meta=meta) as w:
            for inst in list(specs):
                if not specs[inst].startswith("builtin:"):
                    w.add_instrument(inst, base / specs[inst])
            pw = w.procedure(s["procedure"], cam, kinematics_in_camera_frame=camera_pose is None)
            for arm, (inst, log, jaw, rcm) in logs.items():
                for k, t in enumerate(log.timestamps):
                    q = log.joints[k]
                    j = float(jaw[k]) if jaw is not None else None
                    poses = forward_kinematics(PSMJoints(*map(float, q), jaw=j if j is not None else 0.3), rcm)
                    for part in PARTS:
                        pw.add_kinematics(float(t - shift), arm, inst, part, poses[part], j if part == "tip" else None)
                    n_rows += 1
            if camera_pose is not None:  # a robot-frame log: the static camera as camera rows at every sample
                for t in sorted({float(t) for _, log, _, _ in logs.values() for t in log.timestamps}):
                    pw.add_kinematics(t - shift, "camera", "endoscope", "camera", camera_pose)
            for k, path in enumerate(track(images, f"import {s['procedure']}", enabled=progress)):
                img = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if img is None:
                    raise DataFormatError("cannot read this image", path)
                pw.add_frame(k, float(frame_t[k]), cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        _validated_move(staging, out, overwrite)
    finally:
        if staging.exists():
            shutil.rmtree(staging, ignore_errors=True)
    return {"procedure": s["procedure"], "frames": len(images), "arms": list(logs), "row_sets": n_rows,
            "clock_offset_s": float(shift), "ik_residual": residuals, "joint_limits": limits,
            "imported_from": source, "warnings": notes}
