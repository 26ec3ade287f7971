"""``kinematics.csv``: reading, writing, checking, and nearest-timestamp matching of frames.

File format (docs/data-format.md)::

    timestamp_s,arm,instrument_type,part,x,y,z,qx,qy,qz,qw[,jaw]

One row per part pose in the robot world frame (metres, quaternion scalar-last). Rows are sorted by
``timestamp_s`` (non-decreasing). The rows of one arm with the same timestamp form a *row set*: an
instrument arm's row set holds exactly one ``base``, ``wrist`` and ``tip`` row of one
``instrument_type``; the endoscope's holds one row with ``arm=camera, instrument_type=endoscope,
part=camera`` (the left camera pose, OpenCV axes). The optional trailing ``jaw`` column is the jaw
opening in radians, filled on tip rows and empty elsewhere.

A frame at time ``t`` takes, for the camera and for every arm of the procedure, the row set with the
nearest timestamp (``numpy.searchsorted``; a tie takes the earlier one). A gap larger than the
tolerance (default :data:`tipseg.matching.DEFAULT_TOLERANCE_S`) is an error naming the frame.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tipseg.data.problems import ProblemLog, at_line, read_csv, strict
from tipseg.errors import DataFormatError, QuaternionError
from tipseg.geometry import QUATERNION_NORM_TOLERANCE, Pose
from tipseg.matching import DEFAULT_TOLERANCE_S
from tipseg.parts import PARTS

CAMERA_ARM = "camera"
CAMERA_PART = "camera"
CAMERA_INSTRUMENT = "endoscope"
KINEMATICS_COLUMNS: tuple[str, ...] = ("timestamp_s", "arm", "instrument_type", "part",
                                       "x", "y", "z", "qx", "qy", "qz", "qw")
OPTIONAL_KINEMATICS_COLUMNS: tuple[str, ...] = ("jaw",)
_FLOAT_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


@dataclass(frozen=True)
class ArmKinematics:
    """One arm's matched row set."""

    arm: str  #: e.g. "psm1"
    instrument_type: str  #: key of dataset.yaml ``instruments``
    parts: dict[str, Pose]  #: "base", "wrist", "tip" -> pose of that part frame in the world
    jaw: float | None  #: jaw opening angle in radians (optional ``jaw`` column on tip rows)
    timestamp_s: float  #: timestamp of the matched kinematics rows


@dataclass(frozen=True)
class FrameKinematics:
    """The kinematics matched to one frame."""

    timestamp_s: float  #: the frame's timestamp
    camera: Pose  #: left camera pose in the world (OpenCV axes), from the camera rows
    arms: dict[str, ArmKinematics]  #: by arm name, in name order (= the arm index order)

    def in_camera(self, arm: str, part: str) -> Pose:
        """Pose of ``part`` of ``arm`` in the left camera frame (``camera^-1 @ part``)."""
        return self.camera.inverse() @ self.arms[arm].parts[part]


@dataclass(frozen=True)
class KinematicsRow:
    """One row of kinematics.csv, for writing."""

    timestamp_s: float
    arm: str
    instrument_type: str
    part: str
    pose: Pose
    jaw: float | None = None


def check_row_fields(arm: str, instrument_type: str, part: str, jaw: float | None,
                     instrument_types: Iterable[str] | None = None) -> list[str]:
    """Problems with the non-numeric fields of a row (empty list when fine). Shared by reader and writer."""
    out = []
    if not arm or "," in arm or arm != arm.strip():
        out.append(f"arm {arm!r} must be a non-empty name without commas or surrounding spaces")
    if part == CAMERA_PART or arm == CAMERA_ARM:
        if part != CAMERA_PART or arm != CAMERA_ARM:
            out.append(f"camera rows need arm={CAMERA_ARM} and part={CAMERA_PART} (got arm={arm!r}, part={part!r})")
        elif instrument_type != CAMERA_INSTRUMENT:
            out.append(f"camera rows need instrument_type={CAMERA_INSTRUMENT} (got {instrument_type!r})")
    elif part not in PARTS:
        out.append(f"part {part!r} is not one of {', '.join(PARTS)}, {CAMERA_PART}")
    elif not instrument_type:
        out.append("instrument_type is empty")
    elif instrument_types is not None and instrument_type not in set(instrument_types):
        known = ", ".join(sorted(instrument_types)) or "none"
        out.append(f"instrument_type {instrument_type!r} is not in dataset.yaml instruments ({known})")
    if jaw is not None:
        if not math.isfinite(jaw):
            out.append(f"jaw is {jaw}")
        elif part != "tip":
            out.append(f"jaw is given on a {part} row; only tip rows carry the jaw angle")
    return out


# ---------------------------------------------------------------------------------------------------
# The parsed table
# ---------------------------------------------------------------------------------------------------
@dataclass
class _Track:
    """Row sets of one arm (or the camera), in time order, as arrays."""

    timestamps: np.ndarray  # (N,)
    instrument_types: list[str]  # (N,)
    positions: dict[str, np.ndarray]  # part -> (N, 3)
    quaternions: dict[str, np.ndarray]  # part -> (N, 4), unit
    jaw: np.ndarray  # (N,), NaN = none
    lines: np.ndarray | None = None  # (N,) the kinematics.csv line of each row set's first row

    def pose(self, part: str, i: int) -> Pose:
        return Pose(self.positions[part][i], self.quaternions[part][i])


@dataclass
class KinematicsTable:
    """A parsed kinematics.csv: one time track per arm and one for the camera."""

    path: Path
    arms: dict[str, _Track] = field(default_factory=dict)  # sorted by name
    camera: _Track | None = None
    n_rows: int = 0
    static_camera: Pose | None = None  # camera.yaml's static pose (then there are no camera rows)
    #: applied to every matched frame unless ``match(..., logged=True)``: a calibration (tipseg calibrate;
    #: tipseg.correction.attach_calibration), None: the kinematics as logged
    transform: Callable[[FrameKinematics], FrameKinematics] | None = None
    #: the kinematics clock's lag behind the video (s; a calibration's ``latency_s``): unless ``logged``, a frame
    #: at ``t`` is matched to the rows at ``t + time_offset_s``, interpolated
    time_offset_s: float = 0.0

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Arm names in name order; an arm's index (LabelMe group_id, instance id) is its position here."""
        return tuple(self.arms)

    @property
    def instrument_types(self) -> set[str]:
        return {t for tr in self.arms.values() for t in tr.instrument_types}

    @property
    def time_range(self) -> tuple[float, float] | None:
        ts = [tr.timestamps for tr in [*self.arms.values(), self.camera] if tr is not None and len(tr.timestamps)]
        if not ts:
            return None
        return float(min(t[0] for t in ts)), float(max(t[-1] for t in ts))

    def _nearest(self, track: _Track, t: float, tol: float, who: str, where: str) -> int:
        ts = track.timestamps
        i = int(np.searchsorted(ts, t))
        cands = [j for j in (i - 1, i) if 0 <= j < len(ts)]
        j = min(cands, key=lambda k: abs(ts[k] - t))
        gap = abs(float(ts[j]) - t)
        if gap > tol:
            raise DataFormatError(
                f"no {who} kinematics within {tol:g} s of t={t:g} s (nearest at {float(ts[j]):g} s, gap {gap:.3g} s) "
                f"in {self.path}", where)
        return j

    def _bracket(self, track: _Track, t: float, tol: float, who: str, where: str) -> tuple[int, int, float]:
        """(i, j, w) with t = (1 - w) ts[i] + w ts[j] inside the track, else the nearest sample (w = 0).

        The nearer of the two samples must lie within ``tol`` (a frame is never matched to stale
        kinematics); outside the track's time range nothing is extrapolated."""
        ts = track.timestamps
        k = int(np.searchsorted(ts, t))
        if 0 < k < len(ts) and track.instrument_types[k - 1] == track.instrument_types[k]:
            i, j = k - 1, k
            if min(t - ts[i], ts[j] - t) > tol:
                self._nearest(track, t, tol, who, where)  # raises, naming the gap
            span = float(ts[j] - ts[i])
            return i, j, (t - float(ts[i])) / span if span > 0 else 0.0
        n = self._nearest(track, t, tol, who, where)
        return n, n, 0.0

    def _interpolated(self, track: _Track, part: str, i: int, j: int, w: float) -> Pose:
        """Linear in position, spherical-linear (slerp, scipy) in rotation."""
        if i == j or w == 0.0:
            return track.pose(part, i)
        from scipy.spatial.transform import Rotation, Slerp

        q = Slerp([0.0, 1.0], Rotation.from_quat(track.quaternions[part][[i, j]]))([w]).as_quat()[0]
        x = (1 - w) * track.positions[part][i] + w * track.positions[part][j]
        return Pose(x, q)

    def match(self, timestamp_s: float, tolerance_s: float = DEFAULT_TOLERANCE_S,
              where: str | None = None, mode: str = "nearest", logged: bool = False,
              shift_s: float | None = None) -> FrameKinematics:
        """The camera's and every arm's kinematics at ``timestamp_s``; raises :class:`DataFormatError` naming ``where``.

        ``mode="nearest"`` takes each track's nearest row set (the paper); ``"interpolate"`` blends the two
        row sets around the frame (position linearly, rotation by slerp, jaw linearly). Either way a frame
        whose nearest kinematics are more than ``tolerance_s`` away is an error, never silently used. Through
        :attr:`transform` (a calibration) unless ``logged``. ``shift_s``: read the rows at ``timestamp_s +
        shift_s``, interpolated (a kinematics clock that lags the video); default :attr:`time_offset_s`, or 0 if
        ``logged``. The frame keeps its own ``timestamp_s``.
        """
        if mode not in ("nearest", "interpolate"):
            raise ValueError(f"mode must be 'nearest' or 'interpolate', not {mode!r}")
        where = where or f"{self.path} (t={timestamp_s:g} s)"
        shift = shift_s if shift_s is not None else (0.0 if logged else self.time_offset_s)
        if shift:
            mode = "interpolate"
        frame_t = float(timestamp_s)
        t = frame_t + float(shift)
        if self.static_camera is not None:
            camera = self.static_camera
        elif self.camera is None or not len(self.camera.timestamps):
            raise DataFormatError(f"{self.path} has no camera rows (arm={CAMERA_ARM})", where)
        elif mode == "nearest":
            c = self._nearest(self.camera, t, tolerance_s, "camera", where)
            camera = self.camera.pose(CAMERA_PART, c)
        else:
            ci, cj, cw = self._bracket(self.camera, t, tolerance_s, "camera", where)
            camera = self._interpolated(self.camera, CAMERA_PART, ci, cj, cw)
        arms = {}
        for name, tr in self.arms.items():
            if mode == "nearest":
                i = j = self._nearest(tr, t, tolerance_s, f"arm {name}", where)
                w = 0.0
            else:
                i, j, w = self._bracket(tr, t, tolerance_s, f"arm {name}", where)
            jaw = float((1 - w) * tr.jaw[i] + w * tr.jaw[j])
            arms[name] = ArmKinematics(
                arm=name, instrument_type=tr.instrument_types[i],
                parts={p: self._interpolated(tr, p, i, j, w) for p in PARTS},
                jaw=None if math.isnan(jaw) else jaw,
                timestamp_s=float(tr.timestamps[i] if w <= 0.5 else tr.timestamps[j]))
        k = FrameKinematics(timestamp_s=frame_t, camera=camera, arms=arms)
        return k if logged or self.transform is None else self.transform(k)


def _parse_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def read_kinematics(path: str | Path, instrument_types: Iterable[str] | None = None,
                    log: ProblemLog | None = None, static_camera: Pose | None = None) -> KinematicsTable:
    """Parse and check a kinematics.csv.

    ``instrument_types``: the dataset's instrument keys (rows naming another type are problems).
    With a strict ``log`` (default) the first problem raises :class:`DataFormatError` naming the file and
    line; with a collecting one every problem is recorded and bad rows / row sets are skipped.
    """
    path = Path(path)
    log = strict() if log is None else log
    table = KinematicsTable(path=path, static_camera=static_camera)
    known = None if instrument_types is None else set(instrument_types)
    reader = read_csv(path, "kinematics", log)
    if reader is None:
        return table
    # arm -> list of row sets; a row set = [timestamp, first line, {part: (pos, quat, jaw, type)}]
    sets: dict[str, list] = {}
    tainted: set[tuple[str, float]] = set()
    header = next(reader, None)
    if header is None:
        log.report("empty file; expected the header " + ",".join(KINEMATICS_COLUMNS), path)
        return table
    header = [h.strip() for h in header]
    missing = [c for c in KINEMATICS_COLUMNS if c not in header]
    unknown = [c for c in header if c not in KINEMATICS_COLUMNS + OPTIONAL_KINEMATICS_COLUMNS]
    dupes = sorted({c for c in header if header.count(c) > 1})
    if missing or unknown or dupes:
        msg = []
        if missing:
            msg.append(f"missing column(s) {', '.join(missing)}")
        if unknown:
            msg.append(f"unknown column(s) {', '.join(unknown)}")
        if dupes:
            msg.append(f"repeated column(s) {', '.join(dupes)}")
        log.report("; ".join(msg) + f" (header must be {','.join(KINEMATICS_COLUMNS)}[,jaw])", at_line(path, 1))
        return table
    col = {c: header.index(c) for c in header}
    i_t, i_arm, i_type, i_part = (col[c] for c in ("timestamp_s", "arm", "instrument_type", "part"))
    i_xyz = [col[c] for c in _FLOAT_COLUMNS]
    i_jaw = col.get("jaw")
    last_t = -math.inf
    for line, row in enumerate(reader, start=2):
        table.n_rows += 1
        where = at_line(path, line)
        if not row or all(not f.strip() for f in row):
            log.report("empty row", where)
            continue
        if len(row) == len(header) - 1 and i_jaw == len(header) - 1:
            row.append("")  # the optional trailing jaw left out entirely
        if len(row) != len(header):
            log.report(f"{len(row)} fields, the header has {len(header)}", where)
            continue
        bad = []
        t = _parse_float(row[i_t])
        if t is None or not math.isfinite(t):
            bad.append(f"timestamp_s is {row[i_t]!r}, not a finite number")
        vals = []
        for c, i in zip(_FLOAT_COLUMNS, i_xyz):
            v = _parse_float(row[i])
            if v is None or not math.isfinite(v):
                bad.append(f"{c} is {row[i]!r}, not a finite number")
            vals.append(v)
        jaw = None
        if i_jaw is not None and row[i_jaw].strip():
            jaw = _parse_float(row[i_jaw])
            if jaw is None:
                bad.append(f"jaw is {row[i_jaw]!r}, not a number")
                jaw = None
        arm, itype, part = row[i_arm], row[i_type].strip(), row[i_part].strip()
        bad += check_row_fields(arm, itype, part, jaw, known)
        if t is not None and math.isfinite(t):
            if t < last_t:
                bad.append(f"timestamps are not sorted: {t:g} s comes after {last_t:g} s")
            else:
                last_t = t
        if not bad:
            norm = math.sqrt(sum(v * v for v in vals[3:]))
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                log.report(f"quaternion (qx,qy,qz,qw)={tuple(vals[3:])} has norm {norm:.6f}, not 1 "
                           f"(tolerance {QUATERNION_NORM_TOLERANCE:g})", where, QuaternionError)
                tainted.add((arm, t))
                continue
        if bad:
            for b in bad:
                log.report(b, where)
            if t is not None:
                tainted.add((arm, t))  # its row set is dropped without a second, derived problem
            continue
        q = [v / norm for v in vals[3:]]
        arm_sets = sets.setdefault(arm, [])
        if not arm_sets or arm_sets[-1][0] != t:
            arm_sets.append([t, line, {}])
        rs = arm_sets[-1][2]
        if part in rs:
            log.report(f"arm {arm} has a second {part} row at t={t:g} s (first on line {rs[part][4]})", where)
            continue
        rs[part] = (vals[:3], q, jaw, itype, line)
    _build_tracks(table, sets, tainted, log)
    return table


def _build_tracks(table: KinematicsTable, sets: dict[str, list], tainted: set, log: ProblemLog) -> None:
    for arm in sorted(sets):
        parts = (CAMERA_PART,) if arm == CAMERA_ARM else PARTS
        good = []
        for t, line, rs in sets[arm]:
            if (arm, t) in tainted:
                continue
            where = at_line(table.path, line)
            lacking = [p for p in parts if p not in rs]
            if lacking:
                log.report(f"arm {arm} at t={t:g} s lacks the {', '.join(lacking)} row(s)", where)
                continue
            types = sorted({rs[p][3] for p in parts})
            if len(types) > 1:
                log.report(f"arm {arm} at t={t:g} s mixes instrument types {', '.join(types)}", where)
                continue
            good.append((t, rs, line))
        if not good:
            continue
        n = len(good)
        jaw = np.full(n, np.nan)
        if "tip" in parts:
            jaw[:] = [np.nan if rs["tip"][2] is None else rs["tip"][2] for _, rs, _ in good]
        track = _Track(
            timestamps=np.array([t for t, _, _ in good], dtype=np.float64),
            instrument_types=[rs[parts[0]][3] for _, rs, _ in good],
            positions={p: np.array([rs[p][0] for _, rs, _ in good], dtype=np.float64) for p in parts},
            quaternions={p: np.array([rs[p][1] for _, rs, _ in good], dtype=np.float64) for p in parts},
            jaw=jaw, lines=np.array([line for _, _, line in good], dtype=np.int64))
        if arm == CAMERA_ARM:
            table.camera = track
        else:
            table.arms[arm] = track
    if table.camera is None and table.static_camera is None:
        log.report(f"no camera rows (arm={CAMERA_ARM}, part={CAMERA_PART}, instrument_type={CAMERA_INSTRUMENT}); "
                   "for a static camera give its pose once in camera.yaml (pose: or kinematics_frame: camera)",
                   table.path)
    elif table.camera is not None and table.static_camera is not None:
        log.report("camera rows here and a static camera pose in camera.yaml: keep one of the two", table.path)


#: Decimals kept in kinematics.csv's poses and jaw (metres, unit quaternions, radians): 1 nm and 1 nrad, far
#: below any robot's resolution. Rounding there makes the file's bytes the same on every CPU: OpenBLAS picks
#: its kernels per CPU and the generator's matrix products differ in their last bits (up to 3e-16), which a
#: full-precision repr writes out (docs/synthetic-data.md, "Determinism").
POSE_DECIMALS = 9


def _fmt(v: float) -> str:
    return repr(float(v))


def _fmt_pose(v: float) -> str:
    """``v`` rounded to :data:`POSE_DECIMALS`, with -0.0 written as 0.0 (a last-bit -1e-17 is not a sign)."""
    return repr(round(float(v), POSE_DECIMALS) + 0.0)


def write_kinematics(path: str | Path, rows: Iterable[KinematicsRow]) -> int:
    """Write rows sorted by timestamp (stable); the ``jaw`` column only when some row has a jaw. Returns #rows."""
    rows = sorted(rows, key=lambda r: r.timestamp_s)
    with_jaw = any(r.jaw is not None for r in rows)
    header = list(KINEMATICS_COLUMNS) + (["jaw"] if with_jaw else [])
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        for r in rows:
            out = [_fmt(r.timestamp_s), r.arm, r.instrument_type, r.part, *map(_fmt_pose, r.pose.as_row())]
            if with_jaw:
                out.append("" if r.jaw is None else _fmt_pose(r.jaw))
            w.writerow(out)
    return len(rows)
