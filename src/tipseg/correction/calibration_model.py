"""A calibration: the kinematics terms that stay put over a procedure, its file, and applying it.

For the logged camera ``C`` and an arm's logged part poses ``B`` (base), ``W`` (wrist), ``T`` (tip) in the
world, a calibration gives, for every frame,

    C' = C E(t)                                       E: the hand-eye correction (camera frame), as in a Correction;
                                                      constant, or with the drift term E(t) = E0 Exp((t - t_ref) r)
                                                      (:class:`CameraDrift`)
    B' = Trans(s) Rot_c(w) B Trans_z(d_ins) Rz(d_roll)  c: the arm's pivot (remote centre of motion) in the world,
                                                      w: a world rotation about it (the outer yaw / pitch offsets),
                                                      s: a shift of the pivot (zero unless the RCM check moved it)
    wrist pitch' = (1 + g) q5 + d_pitch               q5, q6: the logged wrist angles, read off B^-1 W and W^-1 T;
    wrist yaw'   = (1 + g) q6 + d_yaw                 g: the wrist gain (cable stretch loses a share of each angle)
    jaw' = jaw + d_jaw

Each is a joint of the dVRK chain (tipseg.instruments.kinematics): the insertion slides along the base's z,
the roll turns about it, the wrist pitch about the wrist frame's z and the wrist yaw about the tip frame's
x (the dVRK tool-tip rotation makes a yaw change ``+d`` a turn of ``-d`` there). A frame's terms are
expressed as the per-frame :class:`tipseg.correction.Correction` they amount to, so one applier serves
the fit and every verb: :meth:`Calibration.correction` and :meth:`Calibration.apply`.

The file (YAML, docs/correction.md "Calibration file") holds the terms, their standard deviations, the
frames used, the fit's report and the provenance (commit, dataset fingerprint, generator version).
:func:`attach_calibration` hangs it on a read dataset, so every reader of the procedure's kinematics gets
the calibrated ones (tipseg.data.KinematicsTable.transform).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from tipseg.correction.parameters import ArmCorrection, Correction
from tipseg.errors import TipsegError
from tipseg.geometry import Pose
from tipseg.parts import PARTS

#: the file's format version (``tipseg_calibration`` key): 2 adds the hand-eye drift (``camera_drift``), 3 the
#: kinematics latency (``kinematics_latency_ms``); a calibration is written at the lowest version that holds its
#: terms (1 without either, as before), so that older tipseg still reads it and refuses a term it would ignore
FORMAT_VERSION = 3
READ_VERSIONS = (1, 2, 3)
#: what happens to the drift beyond the window it was fitted on: held at the window's ends, or extrapolated
DRIFT_BEYOND = ("clamp", "extrapolate")
#: an arm's terms in vector order (``rcm_rotation`` and ``rcm_shift`` are 3-vectors in the world frame)
ARM_TERMS = ("rcm_rotation", "insertion", "roll", "wrist_pitch", "wrist_yaw", "wrist_gain", "jaw", "rcm_shift")
_SIZES = {"rcm_rotation": 3, "rcm_shift": 3}
#: file units of each term: (unit, factor from SI)
UNITS = {"rcm_rotation": ("rad", 1.0), "insertion": ("m", 1.0), "roll": ("rad", 1.0), "wrist_pitch": ("rad", 1.0),
         "wrist_yaw": ("rad", 1.0), "wrist_gain": ("", 1.0), "jaw": ("rad", 1.0), "rcm_shift": ("m", 1.0)}

_RX_M90 = Rotation.from_euler("x", -np.pi / 2).as_matrix()  # Rx(-pi/2): the wrist links' twist (modified DH)
_TOOLTIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # the dVRK tool-tip rotation


def wrist_angles(parts: dict[str, Pose]) -> tuple[float, float]:
    """The logged wrist pitch and yaw (radians) of an arm's part poses: ``B^-1 W = Rx(-pi/2) Rz(q5 - pi/2)`` and
    ``W^-1 T = Rx(-pi/2) Tx(a) Rz(q6 - pi/2) R_tooltip`` (tipseg.instruments.kinematics)."""
    B, W, T = (parts[p].rotation.as_matrix() for p in PARTS)
    M5 = _RX_M90.T @ B.T @ W
    M6 = _RX_M90.T @ W.T @ T @ _TOOLTIP.T
    return float(np.arctan2(M5[1, 0], M5[0, 0]) + np.pi / 2), float(np.arctan2(M6[1, 0], M6[0, 0]) + np.pi / 2)


@dataclass(frozen=True)
class LoggedArm:
    """What a calibration reads of one arm on one frame: the logged base rotation and position (world), the
    logged camera's rotation, and the logged wrist angles."""

    BR: np.ndarray
    Bt: np.ndarray
    CR: np.ndarray
    q5: float
    q6: float

    @staticmethod
    def of(camera: Pose, parts: dict[str, Pose]) -> LoggedArm:
        return LoggedArm(parts["base"].rotation.as_matrix(), np.asarray(parts["base"].position, dtype=np.float64),
                         camera.rotation.as_matrix(), *wrist_angles(parts))


def _exp(v) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(v, dtype=np.float64).reshape(3, 1))[0]


def _skew(v) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def left_jacobian(v) -> np.ndarray:
    """SO(3)'s left Jacobian: ``Exp(v + d) = Exp(J_l(v) d) Exp(v)`` to first order (its right one is ``J_l(-v)``)."""
    v = np.asarray(v, dtype=np.float64)
    t = float(np.linalg.norm(v))
    S = _skew(v)
    if t < 1e-8:
        return np.eye(3) + S / 2
    return np.eye(3) + (1 - np.cos(t)) / t**2 * S + (t - np.sin(t)) / t**3 * S @ S


@dataclass(frozen=True)
class ArmCalibration:
    """One arm's constant terms (SI units; see the module docstring) and its pivot ``pivot`` (world, metres)."""

    pivot: tuple[float, float, float]
    rcm_rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    insertion: float = 0.0
    roll: float = 0.0
    wrist_pitch: float = 0.0
    wrist_yaw: float = 0.0
    wrist_gain: float = 0.0
    jaw: float = 0.0
    rcm_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma: dict = field(default_factory=dict)  #: standard deviation per term (same units), where estimated

    @property
    def vector(self) -> np.ndarray:
        """The terms in :data:`ARM_TERMS` order (12 numbers)."""
        return np.concatenate([np.atleast_1d(np.asarray(getattr(self, t), dtype=np.float64)) for t in ARM_TERMS])

    def with_vector(self, v) -> ArmCalibration:
        v, out, i = np.asarray(v, dtype=np.float64), {}, 0
        for t in ARM_TERMS:
            n = _SIZES.get(t, 1)
            out[t] = tuple(float(x) for x in v[i:i + n]) if n > 1 else float(v[i])
            i += n
        return replace(self, **out)

    def terms(self, la: LoggedArm) -> tuple[np.ndarray, np.ndarray, float, float, float]:
        """The per-frame correction of one arm (``(Rot(omega) as a matrix, tau, wrist pitch, wrist yaw, jaw)``, as in
        :class:`ArmCorrection`) for its logged state ``la``: the module docstring's equations."""
        Rw = _exp(self.rcm_rotation)
        c = np.asarray(self.pivot, dtype=np.float64)
        new_t = np.asarray(self.rcm_shift) + Rw @ (la.Bt + la.BR[:, 2] * self.insertion - c) + c
        omega = la.BR.T @ Rw @ la.BR @ _exp([0.0, 0.0, self.roll])
        tau = la.CR.T @ (new_t - la.Bt)
        return omega, tau, self.wrist_gain * la.q5 + self.wrist_pitch, -(self.wrist_gain * la.q6 + self.wrist_yaw), self.jaw

    def terms_jacobian(self, la: LoggedArm) -> np.ndarray:
        """(9, 12): the derivative of :meth:`terms` (``omega`` as a right perturbation of its matrix, then tau,
        pitch, yaw, jaw: the per-frame fit's coordinates) with respect to :attr:`vector`."""
        D = np.zeros((9, 12))
        Rw, Jl = _exp(self.rcm_rotation), left_jacobian(self.rcm_rotation)
        Rz = _exp([0.0, 0.0, self.roll])
        x = la.BR[:, 2] * self.insertion + la.Bt - np.asarray(self.pivot, dtype=np.float64)
        D[0:3, 0:3] = (Rw @ la.BR @ Rz).T @ Jl  # Exp(Jl d) Rw: a right perturbation of BR^T Rw BR Rz
        D[0:3, 4] = [0.0, 0.0, 1.0]  # roll
        D[3:6, 0:3] = -la.CR.T @ _skew(Rw @ x) @ Jl
        D[3:6, 3] = la.CR.T @ Rw @ la.BR[:, 2]  # insertion
        D[6, 5], D[6, 7] = 1.0, la.q5  # wrist pitch offset, gain
        D[7, 6], D[7, 7] = -1.0, -la.q6  # wrist yaw offset, gain
        D[8, 8] = 1.0  # jaw
        D[3:6, 9:12] = la.CR.T  # the pivot shift
        return D

    def correction(self, camera: Pose, parts: dict[str, Pose]) -> ArmCorrection:
        """The per-frame correction these terms amount to for one frame's logged poses (``camera``: logged)."""
        return self.correction_of(LoggedArm.of(camera, parts))

    def correction_of(self, la: LoggedArm) -> ArmCorrection:
        omega, tau, p, y, jaw = self.terms(la)
        return ArmCorrection(tuple(cv2.Rodrigues(omega)[0].ravel()), tuple(tau), p, y, jaw)


@dataclass(frozen=True)
class CameraDrift:
    """The hand-eye correction's drift, linear in time over the window it was fitted on: ``E(t) = E0 Exp(dt r)``
    with ``dt = t - t_ref`` (``t`` held to ``[start, end]`` when ``beyond`` is ``"clamp"``), ``r`` = ``rate``: a
    rotation rate (rad/s, 3) and a translation rate (m/s, 3) in ``E0``'s frame, ``Exp(x)`` the pose of rotation
    vector ``x[:3]`` and translation ``x[3:]`` (:meth:`Correction.camera_from_vector`)."""

    rate: tuple[float, float, float, float, float, float]
    t_ref: float
    start: float
    end: float
    beyond: str = "clamp"
    sigma: tuple[float, ...] | None = None  #: of the rate (same units)

    def dt(self, t: float) -> float:
        if self.beyond == "clamp":
            t = min(max(float(t), self.start), self.end)
        return float(t) - self.t_ref

    def step(self, t: float) -> Pose:
        """``Exp(dt r)``: the pose ``E0`` is multiplied by at time ``t``."""
        return Correction.camera_from_vector(self.dt(t) * np.asarray(self.rate, dtype=np.float64))


def drift_jacobians(camera_vector, rate, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(6, 6) each: the derivative of ``E(t) = E0 Exp(dt r)`` (a right perturbation of its rotation, then its
    translation: the per-frame fit's camera coordinates) with respect to ``E0``'s vector (rotation vector,
    translation) and to the rate ``r``. With ``E0 = (R0, t0)``: ``E = (R0 Exp(dt w), t0 + R0 dt v)``."""
    rv0 = np.asarray(camera_vector, dtype=np.float64)[:3]
    r = np.asarray(rate, dtype=np.float64)
    R0, Jr0, Rd = _exp(rv0), left_jacobian(-rv0), _exp(dt * r[:3])
    D0, Dr = np.zeros((6, 6)), np.zeros((6, 6))
    D0[0:3, 0:3] = Rd.T @ Jr0
    D0[3:6, 0:3] = -R0 @ _skew(dt * r[3:]) @ Jr0
    D0[3:6, 3:6] = np.eye(3)
    Dr[0:3, 0:3] = left_jacobian(-dt * r[:3]) * dt
    Dr[3:6, 3:6] = R0 * dt
    return D0, Dr


@dataclass(frozen=True)
class Calibration:
    """The hand-eye correction ``camera`` (``E``, a pose in the logged camera frame) and the per-arm terms of
    one procedure; ``meta``: what the file records besides (frames, report, provenance)."""

    procedure: str
    camera: Pose = field(default_factory=Pose.identity)
    arms: dict[str, ArmCalibration] = field(default_factory=dict)
    camera_sigma: tuple[float, ...] | None = None  #: rotation vector (rad, 3), translation (m, 3)
    meta: dict = field(default_factory=dict)
    drift: CameraDrift | None = None  #: the hand-eye's drift; None: a constant hand-eye
    #: the kinematics clock's lag (s): a row stamped t holds the pose of t - latency_s, so a frame at t is
    #: matched to the rows at t + latency_s (:attr:`tipseg.data.KinematicsTable.time_offset_s`)
    latency_s: float = 0.0

    def camera_at(self, t: float | None) -> Pose:
        """The hand-eye correction at time ``t`` (s; the frames' timestamps): ``E0``, times the drift's step."""
        if self.drift is None or t is None:
            return self.camera
        return self.camera @ self.drift.step(t)

    def correction(self, kinematics) -> Correction:
        """The per-frame :class:`Correction` of one frame's logged kinematics (at its timestamp)."""
        arms = {n: self.arms[n].correction(kinematics.camera, a.parts) for n, a in kinematics.arms.items()
                if n in self.arms}
        return Correction(self.camera_at(kinematics.timestamp_s), arms)

    def apply(self, kinematics):
        """The calibrated :class:`tipseg.data.FrameKinematics` of one frame's logged kinematics."""
        return self.correction(kinematics).apply(kinematics)

    @property
    def digest(self) -> str:
        """Hash of the terms (not of the report): the render cache and the dataset fingerprint take it."""
        # at the file's precision, so that a calibration read back has the digest of the one written
        terms = {"procedure": self.procedure, "camera": _floats(Correction.camera_vector(self.camera)),
                 "arms": {n: _floats([*a.pivot, *a.vector]) for n, a in sorted(self.arms.items())}}
        if self.drift is not None:  # only then: a calibration without drift keeps its digest (and cache keys)
            d = self.drift
            terms["drift"] = [*_floats(d.rate), *_floats([d.t_ref, d.start, d.end]), d.beyond]
        if self.latency_s:  # likewise
            terms["latency_ms"] = round(1000 * self.latency_s, 3)
        return hashlib.sha256(json.dumps(terms, sort_keys=True).encode()).hexdigest()[:16]

    # ------------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        rv, t = Correction.camera_vector(self.camera)[:3], np.asarray(self.camera.position)
        cam = {"rotation_vector_rad": _floats(rv), "translation_m": _floats(t),
               "rotation_deg": round(float(np.rad2deg(np.linalg.norm(rv))), 4),
               "translation_mm": round(float(1000 * np.linalg.norm(t)), 4)}
        if self.camera_sigma is not None:
            s = np.asarray(self.camera_sigma)
            cam["sigma"] = {"rotation_deg": _floats(np.rad2deg(s[:3]), 4), "translation_mm": _floats(1000 * s[3:], 4)}
        arms = {}
        for n, a in sorted(self.arms.items()):
            d = {"pivot_m": _floats(a.pivot)}
            for term in ARM_TERMS:
                v = getattr(a, term)
                d[term] = _floats(v) if isinstance(v, tuple) else float(f"{v:.9g}")
            if a.sigma:
                d["sigma"] = {k: (_floats(v, 6) if isinstance(v, (list, tuple)) else round(float(v), 9))
                              for k, v in a.sigma.items()}
            arms[n] = d
        version = FORMAT_VERSION if self.latency_s else (2 if self.drift is not None else 1)
        out = {"tipseg_calibration": version, "procedure": self.procedure,
               "model": ("kinematics read at t + latency; " if self.latency_s else "")
                        + ("C' = C E0 Exp((t - t_ref) rate); " if self.drift is not None else "C' = C E; ") + "B' = Trans(rcm_shift) Rot_pivot(rcm_rotation) B Trans_z(insertion) Rz(roll); "
                         "wrist' = (1 + wrist_gain) wrist + offset; jaw' = jaw + jaw offset (docs/correction.md)",
               "camera": cam}
        if self.latency_s:
            out["kinematics_latency_ms"] = round(1000 * self.latency_s, 3)
        if self.drift is not None:
            d = self.drift
            span = d.end - d.start
            out["camera_drift"] = {
                "rate_rotation_rad_s": _floats(d.rate[:3]), "rate_translation_m_s": _floats(d.rate[3:]),
                "t_ref_s": float(f"{d.t_ref:.9g}"), "window_s": _floats([d.start, d.end]), "beyond": d.beyond,
                "rotation_deg_over_window": round(float(np.rad2deg(np.linalg.norm(d.rate[:3]) * span)), 4),
                "translation_mm_over_window": round(float(1000 * np.linalg.norm(d.rate[3:]) * span), 4)}
            if d.sigma is not None:
                s = np.asarray(d.sigma)
                out["camera_drift"]["sigma"] = {"rate_rotation_deg_s": _floats(np.rad2deg(s[:3]), 4),
                                                "rate_translation_mm_s": _floats(1000 * s[3:], 4)}
        return out | {"arms": arms, **self.meta}


def _floats(v, digits: int = 9) -> list[float]:
    return [float(f"{x:.{digits}g}") for x in np.asarray(v, dtype=np.float64).ravel()]


def write_calibration(path: str | Path, calibration: Calibration) -> Path:
    """Write the YAML file whole or not at all (temporary file + rename)."""
    from tipseg.atomic import atomic_open

    path = Path(path)
    data = json.loads(json.dumps(calibration.to_dict(), default=str))  # plain types only (torch's version string)
    with atomic_open(path, "w") as fh:
        yaml.safe_dump(data, fh, sort_keys=False, width=120)
    return path


def _vec(d: dict, key: str, n: int, where: str) -> tuple[float, ...]:
    v = d.get(key, [0.0] * n)
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) and np.isfinite(x) for x in v):
        raise TipsegError(f"{key}: expected a list of {n} finite numbers, got {v!r}", where)
    return tuple(float(x) for x in v)


def _num(d: dict, key: str, where: str) -> float:
    v = d.get(key, 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise TipsegError(f"{key}: expected a finite number, got {v!r}", where)
    return float(v)


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration file; a missing, unreadable or malformed one is one readable error naming it."""
    path = Path(path)
    if path.is_dir():
        raise TipsegError("is a folder; --calibration takes a calibration file (from tipseg calibrate)", path)
    if not path.is_file():
        raise TipsegError("no such calibration file (make one with tipseg calibrate)", path)
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        raise TipsegError(f"not a YAML file ({type(err).__name__})", path) from None
    if not isinstance(data, dict) or "tipseg_calibration" not in data:
        raise TipsegError("not a tipseg calibration file (no tipseg_calibration key; make one with tipseg calibrate)",
                          path)
    if data["tipseg_calibration"] not in READ_VERSIONS:
        raise TipsegError(f"calibration format {data['tipseg_calibration']!r}; this tipseg reads "
                          f"{' and '.join(map(str, READ_VERSIONS))}", path)
    where = str(path)
    procedure = data.get("procedure")
    if not isinstance(procedure, str) or not procedure:
        raise TipsegError(f"procedure: expected a procedure name, got {procedure!r}", path)
    cam = data.get("camera") or {}
    if not isinstance(cam, dict):
        raise TipsegError("camera: expected a mapping", path)
    rv, t = _vec(cam, "rotation_vector_rad", 3, where + ": camera"), _vec(cam, "translation_m", 3, where + ": camera")
    if np.linalg.norm(rv) > np.pi:
        raise TipsegError("camera.rotation_vector_rad: longer than pi (a calibration is a small correction)", path)
    arms = {}
    for name, d in (data.get("arms") or {}).items():
        w = f"{where}: arms.{name}"
        if not isinstance(d, dict):
            raise TipsegError("expected a mapping of terms", w)
        terms = {t: (_vec(d, t, 3, w) if _SIZES.get(t, 1) == 3 else _num(d, t, w)) for t in ARM_TERMS}
        arms[str(name)] = ArmCalibration(_vec(d, "pivot_m", 3, w), **terms, sigma=d.get("sigma") or {})
    drift = _read_drift(data.get("camera_drift"), where)
    latency_ms = _num(data, "kinematics_latency_ms", where)
    if abs(latency_ms) > 1000:
        raise TipsegError(f"kinematics_latency_ms: {latency_ms:g} ms is not a clock lag (|latency| <= 1000 ms)", path)
    meta = {k: v for k, v in data.items()
            if k not in ("tipseg_calibration", "procedure", "model", "camera", "arms", "camera_drift",
                         "kinematics_latency_ms")}
    return Calibration(procedure, Correction.camera_from_vector([*rv, *t]), arms, None, meta, drift, latency_ms / 1000)


def _read_drift(d, where: str) -> CameraDrift | None:
    if d is None:
        return None
    w = where + ": camera_drift"
    if not isinstance(d, dict):
        raise TipsegError("expected a mapping", w)
    rate = _vec(d, "rate_rotation_rad_s", 3, w) + _vec(d, "rate_translation_m_s", 3, w)
    start, end = _vec(d, "window_s", 2, w)
    if end < start:
        raise TipsegError(f"window_s: expected [start, end] with start <= end, got {[start, end]}", w)
    beyond = d.get("beyond", "clamp")
    if beyond not in DRIFT_BEYOND:
        raise TipsegError(f"beyond: expected one of {', '.join(DRIFT_BEYOND)}, got {beyond!r}", w)
    return CameraDrift(rate, _num(d, "t_ref_s", w), start, end, beyond)


@dataclass(frozen=True)
class Attached:
    calibration: Calibration
    notes: list[str]  #: warnings for the user (a calibration made on other data)


def attach_calibration(dataset, calibration: Calibration | str | Path, where: str | Path | None = None) -> Attached:
    """Apply ``calibration`` to its procedure of a read dataset: from now on that procedure's frame kinematics
    are the calibrated ones (every verb reads them through :meth:`tipseg.data.KinematicsTable.match`), and its
    render cache key and the dataset fingerprint change with it. An unknown procedure or arm is an error naming
    the file; a calibration made on data of another fingerprint is a note."""
    from tipseg.data.fingerprint import dataset_fingerprint

    cal = read_calibration(calibration) if isinstance(calibration, (str, Path)) else calibration
    where = where if where is not None else (calibration if isinstance(calibration, (str, Path)) else "calibration")
    if cal.procedure not in dataset.procedures:
        raise TipsegError(f"calibrates procedure {cal.procedure!r}, which dataset {dataset.root} does not have "
                          f"(it has {', '.join(dataset.procedures)})", where)
    proc = dataset.procedures[cal.procedure]
    if not proc.has_kinematics:
        raise TipsegError(f"procedure {cal.procedure} has no kinematics to calibrate (an image-only procedure)", where)
    unknown = sorted(set(cal.arms) - set(proc.arms))
    if unknown:
        raise TipsegError(f"arm(s) {', '.join(unknown)} not in procedure {cal.procedure}'s kinematics (it has "
                          f"{', '.join(proc.arms)})", where)
    notes = []
    made_on = cal.meta.get("dataset_fingerprint")
    if made_on and proc.kinematics_digest is None and made_on != (now := dataset_fingerprint(dataset)):
        notes.append(f"{where}: made on data of fingerprint {made_on}; {dataset.root} has {now} (its labels or "
                     "kinematics changed since?)")
    proc.kinematics.transform, proc.kinematics_digest = cal.apply, cal.digest
    proc.kinematics.time_offset_s = cal.latency_s
    return Attached(cal, notes)
