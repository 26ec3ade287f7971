"""Calibration over a window of frames: the kinematics terms that stay put over a procedure (docs/correction.md).

The per-frame fit (tipseg.correction.fit) moves the camera and every arm on each frame; on one frame a
camera rotation and the same motion of every arm look alike, so its camera estimate is not a calibration.
Here the terms constant over the procedure (tipseg.correction.calibration_model) are estimated jointly over
many frames, so that the instruments' motion separates the camera from the arms:

* the hand-eye correction ``E`` (6), and optionally its drift over the window (6: :class:`DriftPrior`):
  ``E(t) = E0 Exp((t - t_ref) r)``, ``t_ref`` the window's mean time, ``r`` a rotation and a translation rate;
* per arm: a rotation about its pivot across the mean shaft (2: the outer yaw and pitch offsets), the
  insertion, roll, wrist pitch, wrist yaw and jaw offsets and a wrist gain (cable stretch): 8;
* the RCM check, after the main fit: a shift of each arm's pivot (3), freed with the rest.

Each arm's pivot (its remote centre of motion) comes from the logs alone: the point nearest every logged
shaft line of the procedure (:func:`shaft_pivot`). On each frame the terms amount to a per-frame
:class:`Correction` (:meth:`Calibration.correction`); the frame's residuals and their Jacobian with respect
to that correction are the per-frame fit's own (:meth:`CorrectionFitter.problem`, ``_Problem.residuals``),
chained through the derivative of the terms-to-correction map (central differences, in the fit's
right-perturbation coordinates). Minimised by ``scipy.optimize.least_squares`` (trust region, soft-L1 loss
weighted as the per-frame cost, Gaussian priors), in ``rounds``: each round re-renders the points under the
current estimate. Two covariances (:func:`_covariance`): ``(J^T J / s^2 + P)^-1`` with ``s^2`` the inlier
residual variance and ``P`` the prior precision, every sampled point taken as an independent observation (so
optimistic: neighbouring outline points are not independent), which gives the observability; and the
sandwich over frames, which gives the reported standard deviations and the RCM check.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

from tipseg.config import CalibrationConfig, DeviationConfig, RenderConfig
from tipseg.correction.calibration_model import (
    DRIFT_BEYOND,
    ArmCalibration,
    Calibration,
    CameraDrift,
    LoggedArm,
    drift_jacobians,
    left_jacobian,
)
from tipseg.correction.fit import ARM_PARAMS, CorrectionFitter, _one_blas_thread, _State
from tipseg.correction.metrics import tip_iou, tip_offsets
from tipseg.correction.parameters import Correction
from tipseg.errors import TipsegError
from tipseg.geometry import PinholeCamera, Pose
from tipseg.parts import TIP_ID
from tipseg.render import KinematicsRenderer

#: an arm's estimated terms, in vector order: rotation about the pivot across the mean shaft (2), the joint
#: offsets, the wrist gain, and the pivot shift (3; the RCM check only)
ARM_FREE = ("rcm_rotation_a", "rcm_rotation_b", "insertion", "roll", "wrist_pitch", "wrist_yaw", "wrist_gain", "jaw",
            "rcm_shift_x", "rcm_shift_y", "rcm_shift_z")
CAMERA_FREE = ("camera_rx", "camera_ry", "camera_rz", "camera_tx", "camera_ty", "camera_tz")
#: the hand-eye drift's rate (rad/s, m/s), after the arms' terms in the vector
DRIFT_FREE = ("camera_drift_rx", "camera_drift_ry", "camera_drift_rz", "camera_drift_tx", "camera_drift_ty",
              "camera_drift_tz")
N_ARM = len(ARM_FREE)
_MAIN = np.array([True] * 8 + [False] * 3)


#: When the drift is fitted (:class:`DriftPrior`'s ``stage``).
DRIFT_STAGES = ("joint", "after")


@dataclass(frozen=True)
class DriftPrior:
    """The hand-eye drift term and its Gaussian prior: per axis, the hand-eye may change by ``rotation_deg`` and
    ``translation_mm`` (one standard deviation) across the window, i.e. its rate has the prior standard
    deviation of these over the window's span. The defaults are the error model's drift magnitudes
    (:class:`tipseg.config.DeviationConfig`: the drift's RMS over all three axes, periods of 1-10 minutes).
    ``beyond``: frames after (or before) the window hold the window's end value (``"clamp"``) or extrapolate
    the line (``"extrapolate"``). ``min_span_s``: a window shorter than this (one frame) fits no drift.
    ``stage``: ``"joint"`` fits the drift with every other term; ``"after"`` fits the constant terms first (the
    drift held at 0) and then only the hand-eye and its drift, the arms held at their estimate, so the drift cannot
    trade with the arms' offsets."""

    rotation_deg: float = DeviationConfig().drift_rotation_deg
    translation_mm: float = DeviationConfig().drift_translation_mm
    beyond: str = "clamp"
    min_span_s: float = 1e-3
    stage: str = "joint"

    def __post_init__(self):
        if self.beyond not in DRIFT_BEYOND or not (self.rotation_deg > 0 and self.translation_mm > 0) \
                or self.stage not in DRIFT_STAGES:
            raise TipsegError(f"drift prior: needs rotation_deg and translation_mm > 0, beyond one of "
                              f"{', '.join(DRIFT_BEYOND)} and stage one of {', '.join(DRIFT_STAGES)}, got "
                              f"{self.rotation_deg}, {self.translation_mm}, {self.beyond!r}, {self.stage!r}")

    def as_dict(self) -> dict:
        return {"rotation_deg": self.rotation_deg, "translation_mm": self.translation_mm, "beyond": self.beyond,
                "stage": self.stage}


#: the prior of ``tipseg calibrate --drift`` (and ``bench calibrate --drift``). The API's and the verbs' default is no
#: drift term (``drift=None``): on the development set (two procedures, 20 labelled frames) the term made the
#: hand-eye against each frame's exact correction and the held-out renders worse on both, at every prior width
#: tried (docs/correction.md)
DRIFT = DriftPrior()


# ---------------------------------------------------------------------------------------------------
# pivots and frames
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pivot:
    """An arm's pivot estimated from its logged shafts: ``point`` (world, m), the RMS distance of the shaft
    lines from it (m), the spread of the shaft directions (degrees) and their mean (world unit vector)."""

    point: np.ndarray
    rms_m: float
    spread_deg: float
    direction: np.ndarray
    frames: int


def shaft_pivot(kinematics_list, arm: str) -> Pivot:
    """The point nearest (least squares) every logged shaft line of ``arm`` (base origin, base z axis)."""
    P, D = [], []
    for k in kinematics_list:
        a = k.arms.get(arm)
        if a is not None:
            P.append(np.asarray(a.parts["base"].position, dtype=np.float64))
            D.append(a.parts["base"].rotation.apply([0.0, 0.0, 1.0]))
    if len(P) < 2:
        raise TipsegError(f"arm {arm}: logged in {len(P)} frame(s); its pivot needs two or more")
    P, D = np.array(P), np.array(D)
    proj = np.eye(3)[None] - D[:, :, None] * D[:, None, :]
    x = np.linalg.lstsq(proj.sum(0), np.einsum("nij,nj->i", proj, P), rcond=None)[0]
    rms = float(np.sqrt(np.mean(np.sum(np.einsum("nij,nj->ni", proj, x - P) ** 2, axis=1))))
    mean = D.mean(0) / np.linalg.norm(D.mean(0))
    spread = float(np.rad2deg(np.arccos(np.clip(D @ mean, -1, 1))).max())
    return Pivot(x, rms, spread, mean, len(P))


def _across(direction: np.ndarray) -> np.ndarray:
    """(3, 2): two unit vectors across ``direction``."""
    a = np.cross(direction, [1.0, 0.0, 0.0] if abs(direction[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(direction, a)], axis=1)


def frame_features(kinematics, arms: list[str]) -> np.ndarray:
    """What a frame's pose shows the calibration (mm): per arm the logged tip in the camera frame and the shaft
    direction there (x 50 mm), and the camera's position in the world."""
    f = [1000 * np.asarray(kinematics.camera.position)]
    for n in arms:
        if n in kinematics.arms:
            f.append(1000 * np.asarray(kinematics.in_camera(n, "tip").position))
            f.append(50 * kinematics.in_camera(n, "base").rotation.apply([0.0, 0.0, 1.0]))
        else:
            f.append(np.zeros(6))
    return np.concatenate(f)


def select_frames(kinematics_list, tip_pixels, n: int, min_tip_px: int = 20) -> tuple[list[int], list[dict]]:
    """``(chosen positions, reasons)``: up to ``n`` frames with at least ``min_tip_px`` segmented tip pixels,
    greedily the most diverse in pose (farthest from those chosen already, :func:`frame_features`), starting
    from the frame with the most tip pixels. ``reasons``: one row per candidate (chosen or why not)."""
    arms = sorted({a for k in kinematics_list for a in k.arms})
    feats = np.array([frame_features(k, arms) for k in kinematics_list])
    ok = [i for i, t in enumerate(tip_pixels) if t >= min_tip_px]
    reasons = [{"position": i, "tip_px": int(t), "chosen": False,
                "why": "chosen" if t >= min_tip_px else f"tip not visible (< {min_tip_px} tip pixels)"}
               for i, t in enumerate(tip_pixels)]
    chosen: list[int] = []
    if ok:
        chosen.append(max(ok, key=lambda i: tip_pixels[i]))
        reasons[chosen[0]]["nearest_chosen_mm"] = None
    while len(chosen) < min(n, len(ok)):
        rest = [i for i in ok if i not in chosen]
        d = np.array([np.min(np.linalg.norm(feats[chosen] - feats[i], axis=1)) for i in rest])
        k = int(np.argmax(d))
        chosen.append(rest[k])
        reasons[rest[k]]["nearest_chosen_mm"] = round(float(d[k]), 2)
    for i in ok:
        if i not in chosen:
            reasons[i]["why"] = "not needed: enough more diverse frames"
    for i in chosen:
        reasons[i]["chosen"] = True
    return chosen, reasons


# ---------------------------------------------------------------------------------------------------
# the fit
# ---------------------------------------------------------------------------------------------------
@dataclass
class CalibrationFit:
    calibration: Calibration
    cost_before: float  #: mean data cost per frame (work px^2) at the start and the end
    cost_after: float
    evaluations: int
    seconds: float
    covariance: np.ndarray  #: over :attr:`names`
    names: list[str]  #: the estimated terms, ``camera_*`` then ``<arm>.<term>``
    prior_sigma: np.ndarray
    rcm_check: dict = field(default_factory=dict)
    observability: dict = field(default_factory=dict)
    pivots: dict = field(default_factory=dict)
    latency: dict | None = None  #: the latency search (:func:`calibrate_with_latency`), None if not searched


class _Terms:
    """The vector of every term (camera 6, then :data:`ARM_FREE` per arm, then with a drift :data:`DRIFT_FREE`) and
    the calibration it is; the drift's window is the frames' ``times``."""

    def __init__(self, procedure: str, names: list[str], pivots: dict[str, Pivot], times: list[float] | None = None,
                 drift: DriftPrior | None = None):
        self.procedure, self.names, self.pivots = procedure, names, pivots
        self.basis = {n: _across(pivots[n].direction) for n in names}
        self.n_main = 6 + N_ARM * len(names)
        t = np.asarray(times if times is not None else [], dtype=np.float64)
        self.drift = drift if drift is not None and len(t) and np.ptp(t) >= drift.min_span_s else None
        self.window = (float(t.min()), float(t.max()), float(t.mean())) if self.drift is not None else None
        self.n = self.n_main + (6 if self.drift is not None else 0)
        self.to_model = {}  # (12, 11): the estimated terms -> ArmCalibration.vector
        for n in names:
            M = np.zeros((12, N_ARM))
            M[0:3, 0:2] = self.basis[n]
            M[3:12, 2:11] = np.eye(9)
            self.to_model[n] = M

    def arm(self, name: str, v: np.ndarray) -> ArmCalibration:
        i = 6 + N_ARM * self.names.index(name)
        a = v[i:i + N_ARM]
        return ArmCalibration(tuple(self.pivots[name].point), tuple(self.basis[name] @ a[0:2]), *map(float, a[2:8]),
                              tuple(a[8:11]))

    def camera_drift(self, v: np.ndarray, sigma=None) -> CameraDrift | None:
        if self.drift is None:
            return None
        start, end, ref = self.window
        return CameraDrift(tuple(float(x) for x in v[self.n_main:self.n_main + 6]), ref, start, end, self.drift.beyond,
                           None if sigma is None else tuple(float(x) for x in sigma))

    def calibration(self, v: np.ndarray) -> Calibration:
        return Calibration(self.procedure, Correction.camera_from_vector(v[:6]), {n: self.arm(n, v) for n in self.names},
                           drift=self.camera_drift(v))

    def drift_span(self) -> float:
        return self.window[1] - self.window[0] if self.window else 0.0

    def arm_vector(self, name: str, cal: ArmCalibration) -> np.ndarray:
        ab = self.basis[name].T @ np.asarray(cal.rcm_rotation)
        return np.array([*ab, cal.insertion, cal.roll, cal.wrist_pitch, cal.wrist_yaw, cal.wrist_gain, cal.jaw,
                         *cal.rcm_shift])


class _Window:
    """The frames of one fit: their targets and logged arm states, and per round their problems and fixed
    residual weights."""

    def __init__(self, fitter: CorrectionFitter, camera: PinholeCamera, kinematics: list, segmentations: list,
                 instruments: dict, terms: _Terms, cfg: CalibrationConfig):
        self.fitter, self.kin, self.instruments, self.terms, self.cfg = fitter, kinematics, instruments, terms, cfg
        self.targets = [fitter.target(camera, s) for s in segmentations]
        self.times = [k.timestamp_s for k in kinematics]
        self.logged = [{n: LoggedArm.of(k.camera, a.parts) for n, a in k.arms.items()} for k in kinematics]
        self.rng = np.random.default_rng(cfg.seed)
        self.problems: list = []
        self.weights: list = []
        self._cache: tuple | None = None

    def correction(self, cal: Calibration, f: int) -> Correction:
        return Correction(cal.camera_at(self.times[f]), {n: cal.arms[n].correction_of(la) for n, la in self.logged[f].items()})

    def build(self, v: np.ndarray) -> None:
        """Render each frame's points under the terms ``v`` and fix the round's residual weights."""
        cal = self.terms.calibration(v)
        self.problems, self.weights = [], []
        for f, (k, t) in enumerate(zip(self.kin, self.targets, strict=True)):
            corr = self.correction(cal, f)
            p = self.fitter.problem(t, k, self.instruments, corr, self.rng)
            self.problems.append(p)
            self.weights.append(None if p is None else p.residuals(_State(corr, p.names), False)[2])
        self._cache = None

    def evaluate(self, v: np.ndarray, with_jacobian: bool = True):
        """``(r, J, w)`` over every frame (pixels; J over every term)."""
        key = v.tobytes()
        if self._cache is not None and self._cache[0] == key and (self._cache[2] is not None or not with_jacobian):
            return self._cache[1], self._cache[2], self._cache[3]
        cal = self.terms.calibration(v)
        Dc = np.eye(6)
        Dc[0:3, 0:3] = left_jacobian(-np.asarray(v[0:3]))  # the camera's rotation vector -> a right perturbation
        m = self.terms.n_main
        rs, Js, ws = [], [], []
        for f, (p, w) in enumerate(zip(self.problems, self.weights, strict=True)):
            if p is None:
                continue
            corr = self.correction(cal, f)
            r, J, _ = p.residuals(_State(corr, p.names), with_jacobian)
            rs.append(r)
            ws.append(w)
            if with_jacobian:
                out = np.zeros((len(J), self.terms.n))
                if cal.drift is None:
                    out[:, :6] = J[:, :6] @ Dc
                else:  # E(t) = E0 Exp(dt r): both through the per-frame camera's coordinates
                    D0, Dr = drift_jacobians(v[:6], v[m:m + 6], cal.drift.dt(self.times[f]))
                    out[:, :6], out[:, m:m + 6] = J[:, :6] @ D0, J[:, :6] @ Dr
                for i, n in enumerate(p.names):
                    o = 6 + N_ARM * self.terms.names.index(n)
                    D = cal.arms[n].terms_jacobian(self.logged[f][n]) @ self.terms.to_model[n]
                    out[:, o:o + N_ARM] = J[:, 6 + ARM_PARAMS * i: 6 + ARM_PARAMS * (i + 1)] @ D
                Js.append(out)
        r = np.concatenate(rs) if rs else np.zeros(0)
        J = (np.concatenate(Js) if Js else np.zeros((0, self.terms.n))) if with_jacobian else None
        w = np.concatenate(ws) if ws else np.zeros(0)
        self.lengths = [len(x) for x in rs]  # the rows of each frame, in order
        self._cache = (key, r, J, w)
        return r, J, w


def _prior_sigma(cfg: CalibrationConfig, n_arms: int, drift: DriftPrior | None = None, span_s: float = 0.0) -> np.ndarray:
    """The prior standard deviations of the terms in vector order; the drift's rate: its magnitudes over the
    window's span ``span_s``."""
    deg, mm = np.deg2rad, 1e-3
    cam = [deg(cfg.camera_rotation_deg)] * 3 + [cfg.camera_translation_mm * mm] * 3
    arm = [deg(cfg.rcm_rotation_deg)] * 2 + [cfg.insertion_mm * mm, deg(cfg.roll_deg), deg(cfg.wrist_deg),
                                             deg(cfg.wrist_deg), cfg.wrist_gain, deg(cfg.jaw_deg)] + [cfg.rcm_shift_mm * mm] * 3
    rate = [] if drift is None else ([deg(drift.rotation_deg) / span_s] * 3 + [drift.translation_mm * mm / span_s] * 3)
    return np.array(cam + arm * n_arms + rate)


def _soft_l1(weights: np.ndarray, scale: float, n_data: int):
    """least_squares' callable loss: ``w_i`` times soft-L1 of scale ``scale`` on the data rows, linear on the
    prior rows."""
    c2 = scale**2

    def loss(z):
        rho = np.empty((3, len(z)))
        d = z[:n_data] / c2
        s = np.sqrt(1 + d)
        rho[0, :n_data] = weights * 2 * c2 * (s - 1)
        rho[1, :n_data] = weights / s
        rho[2, :n_data] = -weights / (2 * c2 * s**3)
        rho[0, n_data:], rho[1, n_data:], rho[2, n_data:] = z[n_data:], 1.0, 0.0
        return rho

    return loss


def _solve(window: _Window, v0: np.ndarray, free: np.ndarray, sigma: np.ndarray, cfg: CalibrationConfig):
    """One least_squares over the ``free`` terms from ``v0``: ``(v, data cost before, after, evaluations)``."""
    idx = np.flatnonzero(free)
    sw = np.sqrt(cfg.prior_weight) / sigma[idx]
    _, _, w = window.evaluate(v0, with_jacobian=False)
    n_data = len(w)
    loss = _soft_l1(w, cfg.loss_px, n_data)

    def full(x):
        v = v0.copy()
        v[idx] = x
        return v

    def fun(x):
        r, _, _ = window.evaluate(full(x), with_jacobian=False)
        return np.concatenate([r, x * sw])

    def jac(x):
        _, J, _ = window.evaluate(full(x), with_jacobian=True)
        return np.vstack([J[:, idx], np.diag(sw)])

    def data_cost(x):
        r = fun(x)[:n_data]
        return float(loss(r**2)[0].sum())

    c0 = data_cost(v0[idx])
    res = least_squares(fun, v0[idx], jac=jac, loss=loss, x_scale=sigma[idx], max_nfev=cfg.max_evaluations,
                        method="trf", ftol=1e-6, xtol=1e-8, gtol=1e-8)
    return full(res.x), c0, data_cost(res.x), int(res.nfev)


def _covariance(window: _Window, v: np.ndarray, free: np.ndarray, sigma: np.ndarray, cfg: CalibrationConfig):
    """``(covariance, covariance of the points, data information in prior units, s^2)`` over the free terms.

    * the covariance of the points: ``(J^T J / s^2 + P)^-1`` over the inlier rows (|r| < 3 loss scales), ``s^2``
      their residual variance, ``P`` the prior precision: every sampled point an independent observation;
    * the covariance: the sandwich ``H^-1 (F / (F - 1) sum_f g_f g_f^T) H^-1`` of the fitted cost (``H`` its
      Gauss-Newton Hessian, ``g_f`` frame f's gradient), frames as the independent units: what the spread
      between the frames' pulls says (neighbouring outline points of a frame are not independent).
    """
    idx = np.flatnonzero(free)
    r, J, w = window.evaluate(v, with_jacobian=True)
    inl = (w > 0) & (np.abs(r) < 3 * cfg.loss_px)
    Ji, ri = J[inl][:, idx], r[inl]
    s2 = float(ri @ ri / max(len(ri) - len(idx), 1))
    info = Ji.T @ Ji / max(s2, 1e-12)
    cov_points = np.linalg.inv(info + np.diag(1 / sigma[idx] ** 2))
    # the fitted cost's weights (soft-L1's IRLS weights times the frame weights) and its Hessian
    irls = w / np.sqrt(1 + (r / cfg.loss_px) ** 2)
    Jf = J[:, idx]
    H = Jf.T @ (Jf * irls[:, None]) + np.diag(cfg.prior_weight / sigma[idx] ** 2)
    grads, o = [], 0
    for n in window.lengths:
        grads.append(Jf[o:o + n].T @ (irls[o:o + n] * r[o:o + n]))
        o += n
    G = np.array(grads)
    F = len(G)
    meat = G.T @ G * (F / max(F - 1, 1))
    if F < 2:
        return cov_points, cov_points, info * np.outer(sigma[idx], sigma[idx]), s2
    Hi = np.linalg.inv(H)
    cov = Hi @ meat @ Hi
    cov = cov + np.diag(np.maximum(np.diag(cov_points) - np.diag(cov), 0))  # never below what the points allow
    return cov, cov_points, info * np.outer(sigma[idx], sigma[idx]), s2


def _observability(names: list[str], cov: np.ndarray, info_prior_units: np.ndarray, sigma: np.ndarray) -> dict:
    """Per term the share of its information that comes from the images (1 - posterior / prior variance), and
    the weakest combination of terms (the data information's smallest eigenvalue, prior units)."""
    share = 1 - np.diag(cov) / sigma**2
    evals, evecs = np.linalg.eigh(info_prior_units)
    weak = evecs[:, 0]
    top = np.argsort(-np.abs(weak))[:4]
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    strongest = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if names[i].startswith("camera") != names[j].startswith("camera"):
                strongest.append((abs(corr[i, j]), names[i], names[j], corr[i, j]))
    strongest.sort(reverse=True)
    # within the camera: a tilt and a sideways shift move instruments at one depth alike (d = Z theta), so
    # only the instruments' spread in depth tells them apart
    rot, shift = ([names.index(n) for n in group if n in names] for group in (CAMERA_FREE[:3], CAMERA_FREE[3:]))
    within = sorted(((abs(corr[i, j]), names[i], names[j], corr[i, j]) for i in rot for j in shift), reverse=True)
    return {"data_share": {n: round(float(s), 4) for n, s in zip(names, share, strict=True)},
            "set_by_prior": [n for n, s in zip(names, share, strict=True) if s < 0.5],
            "weakest_direction": {"information_over_prior": round(float(evals[0]), 4),
                                  "terms": {names[i]: round(float(weak[i]), 3) for i in top}},
            "camera_arm_correlations": [{"camera": a, "arm": b, "correlation": round(float(c), 3)}
                                        for _, a, b, c in strongest[:5]],
            "camera_rotation_translation_correlations": [{"rotation": a, "translation": b, "correlation": round(float(c), 3)}
                                                         for _, a, b, c in within[:3]]}


def calibrate_frames(camera: PinholeCamera, kinematics: list, segmentations: list, instruments: dict,
                     config: CalibrationConfig | None = None, pivots: dict[str, Pivot] | None = None,
                     procedure: str = "", pivot_kinematics: list | None = None, progress=None,
                     init: Calibration | None = None, drift: DriftPrior | None = None) -> CalibrationFit:
    """Estimate the constant terms from frames given as logged kinematics and part segmentations (label maps of
    ``camera``'s size, or probabilities). ``pivots``: per arm (default: from ``pivot_kinematics``, by
    default the frames' own). ``progress``: called with a short description after each step. ``init``: start
    from this calibration (its camera, drift and the main terms of its arms; the priors stay centred on zero).
    ``drift``: also fit the hand-eye's drift over the frames' timestamps, with this prior (None: a constant
    hand-eye; so is a window of one instant)."""
    cfg = config or CalibrationConfig()
    t0 = time.perf_counter()
    if not kinematics:
        raise TipsegError("no frames to calibrate from")
    names = sorted({a for k in kinematics for a in k.arms})
    if pivots is None:
        pivots = {n: shaft_pivot(pivot_kinematics or kinematics, n) for n in names}
    terms = _Terms(procedure, names, pivots, [k.timestamp_s for k in kinematics], drift)
    sigma = _prior_sigma(cfg, len(names), terms.drift, terms.drift_span())
    fitter = CorrectionFitter(cfg.correction)
    free = np.concatenate([np.ones(6, bool)] + [_MAIN] * len(names) + [np.ones(terms.n - terms.n_main, bool)])
    v = np.zeros(terms.n)
    if init is not None:
        v[:6] = Correction.camera_vector(init.camera)
        if terms.drift is not None and init.drift is not None:
            v[terms.n_main:] = init.drift.rate
        for i, n in enumerate(names):
            if n in init.arms:
                v[6 + N_ARM * i: 6 + N_ARM * (i + 1)] = terms.arm_vector(n, init.arms[n]) * _MAIN
    cost0 = None
    evals = 0
    with _one_blas_thread():
        window = _Window(fitter, camera, kinematics, segmentations, instruments, terms, cfg)
        after = terms.drift is not None and terms.drift.stage == "after"
        constant = free.copy()
        if after:
            constant[terms.n_main:] = False  # the constant terms first, the drift held at its start
        for r in range(cfg.rounds):
            window.build(v)
            v, c0, c1, n = _solve(window, v, constant, sigma, cfg)
            cost0 = c0 if cost0 is None else cost0
            evals += n
            if progress:
                progress(f"round {r + 1}: data cost {c0:.3g} -> {c1:.3g}")
        if after:  # then the hand-eye and its drift alone, the arms held
            camera_and_drift = np.zeros(terms.n, bool)
            camera_and_drift[:6] = camera_and_drift[terms.n_main:] = True
            window.build(v)
            v, _, c1, n = _solve(window, v, camera_and_drift, sigma, cfg)
            evals += n
            if progress:
                progress(f"drift stage: data cost -> {c1:.3g}")
        cov, cov_points, info, s2 = _covariance(window, v, free, sigma, cfg)
        # the RCM check: free each arm's pivot shift as well, from the main estimate
        free_all = np.ones(terms.n, bool)
        v_check, _, c_check, n = _solve(window, v, free_all, sigma, cfg)
        evals += n
        cov_check, _, _, _ = _covariance(window, v_check, free_all, sigma, cfg)
    all_names = (list(CAMERA_FREE) + [f"{a}.{t}" for a in names for t in ARM_FREE]
                 + (list(DRIFT_FREE) if terms.drift is not None else []))
    fnames = [n for n, f in zip(all_names, free, strict=True) if f]
    cal = terms.calibration(v)
    sd = np.zeros(terms.n)
    sd[free] = np.sqrt(np.diag(cov))
    arms = {}
    for i, n in enumerate(names):
        o = 6 + N_ARM * i
        s = sd[o:o + N_ARM]
        a = cal.arms[n]
        rot_sd = np.abs(terms.basis[n]) @ s[0:2]
        arms[n] = ArmCalibration(a.pivot, a.rcm_rotation, a.insertion, a.roll, a.wrist_pitch, a.wrist_yaw, a.wrist_gain,
                                 a.jaw, a.rcm_shift, {"rcm_rotation": tuple(rot_sd), "insertion": s[2], "roll": s[3],
                                                      "wrist_pitch": s[4], "wrist_yaw": s[5], "wrist_gain": s[6],
                                                      "jaw": s[7]})
    cal = Calibration(procedure, cal.camera, arms, tuple(sd[:6]), drift=terms.camera_drift(v, sd[terms.n_main:]))
    check = _rcm_check(names, v_check, cov_check, cfg, pivots)
    fit = CalibrationFit(cal, float(cost0) / len(kinematics), float(c1) / len(kinematics), evals,
                         time.perf_counter() - t0, cov, fnames, sigma[free], check,
                         _observability(fnames, cov_points, info, sigma[free]))
    fit.observability["residual_rms_px"] = round(float(np.sqrt(s2)), 3)
    sp = np.sqrt(np.diag(cov_points))
    fit.observability["camera_sigma_points"] = {"rotation_deg": [round(float(x), 5) for x in np.rad2deg(sp[:3])],
                                                "translation_mm": [round(float(x), 5) for x in 1000 * sp[3:6]]}
    fit.pivots = pivots
    fit.rcm_check["data_cost_with_shifts"] = round(float(c_check) / len(kinematics), 5)
    return fit


def shifted_kinematics(table, timestamps, shift_s: float) -> list:
    """The logged kinematics of frames at ``timestamps``, read at ``t + shift_s`` (rows interpolated; at 0 the
    nearest rows, as every other reader takes them: :meth:`~tipseg.data.KinematicsTable.match` decides)."""
    return [table.match(t, logged=True, shift_s=shift_s) for t in timestamps]


def _latency_curve(camera, kinematics_at, labels, instruments, calibration, grid) -> list[tuple[float, float]]:
    """(dt in ms, mean tip IoU against ``labels``) of the kinematics read at t + dt, through ``calibration``."""
    renderer = KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    curve = []
    for ms in grid:
        ks = kinematics_at(float(ms) / 1000)
        ious = [tip_iou(renderer.render_frame(camera, calibration.apply(k) if calibration else k, instruments).labels,
                        lab) for k, lab in zip(ks, labels, strict=True)]
        curve.append((float(ms), float(np.mean(ious))))
    return curve


def _best(curve) -> float:
    return max(curve, key=lambda c: (round(c[1], 4), -abs(c[0])))[0]  # the smallest |dt| among equals


def calibrate_with_latency(camera: PinholeCamera, kinematics_at, segmentations: list, instruments: dict,
                           config: CalibrationConfig | None = None, **kwargs) -> CalibrationFit:
    """:func:`calibrate_frames` on ``kinematics_at(dt)``, the frames' logged kinematics read at a shift dt of
    the clock (e.g. ``lambda dt: shifted_kinematics(table, times, dt)``): at dt = 0 unless
    ``config.latency_ms`` > 0 with at least ``config.latency_min_frames`` frames, which estimates the kinematics
    latency too.

    The latency is one number per procedure, found by a search rather than inside the least squares (the data
    term's points come from renders of fixed kinematics, and a shift moves each arm along its own motion). A fit
    made at dt = 0 first absorbs part of a lag into the constant terms and then pulls the search towards 0 (on a
    test with a 60 ms lag it peaked at 30 ms), so: (1) the logged kinematics themselves are rendered at each dt
    of the grid and scored by their mean tip IoU against the segmentations; (2) the terms are fitted at the best
    dt; (3) the search runs again through that fit, and (4) if it moves, the terms are refitted there, from the
    first fit. ``fit.latency`` keeps both curves; ``fit.seconds`` is the whole."""
    cfg = config or CalibrationConfig()
    t0 = time.perf_counter()
    if not cfg.latency_ms or len(segmentations) < cfg.latency_min_frames:
        return calibrate_frames(camera, kinematics_at(0.0), segmentations, instruments, cfg, **kwargs)
    labels = [CorrectionFitter.labels_of(s) for s in segmentations]
    grid = np.round(np.arange(-cfg.latency_ms, cfg.latency_ms + 1e-9, cfg.latency_step_ms), 6)
    logged = _latency_curve(camera, kinematics_at, labels, instruments, None, grid)
    first = _best(logged)
    fit = calibrate_frames(camera, kinematics_at(first / 1000), segmentations, instruments, cfg, **kwargs)
    through = _latency_curve(camera, kinematics_at, labels, instruments, fit.calibration, grid)
    best = _best(through)
    if best != first:
        fit = calibrate_frames(camera, kinematics_at(best / 1000), segmentations, instruments, cfg,
                               init=fit.calibration, **kwargs)
    fit.calibration = replace(fit.calibration, latency_s=best / 1000)
    at = dict(through)
    fit.latency = {"searched_ms": [float(-cfg.latency_ms), float(cfg.latency_ms)], "step_ms": float(cfg.latency_step_ms),
                   "from_logged_ms": first, "estimate_ms": best, "tip_iou_at_estimate": round(at[best], 4),
                   "tip_iou_at_0": None if 0.0 not in at else round(at[0.0], 4),
                   "curve_logged": [[ms, round(v, 4)] for ms, v in logged],
                   "curve": [[ms, round(v, 4)] for ms, v in through]}
    fit.seconds = time.perf_counter() - t0
    return fit


def _rcm_check(names: list[str], v: np.ndarray, cov: np.ndarray, cfg: CalibrationConfig,
               pivots: dict[str, Pivot]) -> dict:
    """Each arm's estimated pivot shift and, per pair of arms, whether their pivots disagree (a wrong RCM): a
    shift common to every arm cannot be told from the hand-eye translation, so only differences count."""
    shifts, covs = {}, {}
    for i, n in enumerate(names):
        o = 6 + N_ARM * i + 8
        shifts[n], covs[n] = v[o:o + 3], cov[o:o + 3, o:o + 3]
    out = {"arms": {n: {"shift_mm": [round(float(x), 3) for x in 1000 * shifts[n]],
                        "sigma_mm": [round(float(x), 3) for x in 1000 * np.sqrt(np.diag(covs[n]))],
                        "pivot_rms_mm": round(1000 * pivots[n].rms_m, 3),
                        "shaft_spread_deg": round(pivots[n].spread_deg, 2)} for n in names},
           "flagged": []}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            oa, ob = 6 + N_ARM * names.index(a) + 8, 6 + N_ARM * names.index(b) + 8
            d = shifts[a] - shifts[b]
            c = cov[oa:oa + 3, oa:oa + 3] + cov[ob:ob + 3, ob:ob + 3] - 2 * cov[oa:oa + 3, ob:ob + 3]
            dist = float(np.linalg.norm(d))
            sd = float(np.sqrt(max(d @ c @ d, 0.0)) / max(dist, 1e-12))
            if dist > cfg.flag_mm * 1e-3 and dist > 3 * sd:
                out["flagged"].append({"arms": [a, b], "disagree_mm": round(1000 * dist, 2), "sigma_mm": round(1000 * sd, 3),
                                       "message": f"the pivots (RCMs) of {a} and {b} disagree by {1000 * dist:.1f} mm: one "
                                                  "arm's RCM (or base frame) is wrong"})
    return out


# ---------------------------------------------------------------------------------------------------
# scoring and pictures
# ---------------------------------------------------------------------------------------------------
def score_frames(camera: PinholeCamera, kinematics: list, labels: list, instances: list, instruments: dict,
                 calibration: Calibration | None, renderer: KinematicsRenderer | None = None,
                 calibrated_from: list | None = None) -> list[dict]:
    """Per frame: the rendered tip IoU and the median tip offset (px) of the logged and the calibrated kinematics
    against the labels (at ``camera``'s size). ``calibrated_from``: the logged kinematics the calibration is
    applied to, when they are read at another time than ``kinematics`` (its latency; default ``kinematics``)."""
    renderer = renderer or KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    rows = []
    for k, kc, lab, inst in zip(kinematics, calibrated_from or kinematics, labels, instances, strict=True):
        row = {}
        for tag, kk in (("before", k), ("after", calibration.apply(kc) if calibration else k)):
            ren = renderer.render_frame(camera, kk, instruments)
            off = tip_offsets(ren.labels, ren.arm_ids, lab, inst)
            row[f"tip_iou_{tag}"] = tip_iou(ren.labels, lab)
            row[f"tip_offset_px_{tag}"] = float(np.median(list(off.values()))) if off else None
        rows.append(row)
    return rows


def summarise_scores(rows: list[dict]) -> dict:
    def col(k):
        return [r[k] for r in rows if r.get(k) is not None]

    out = {"frames": len(rows)}
    for tag in ("before", "after"):
        iou, off = col(f"tip_iou_{tag}"), col(f"tip_offset_px_{tag}")
        out[f"tip_iou_{tag}"] = round(float(np.mean(iou)), 4) if iou else None
        out[f"tip_offset_px_{tag}_median"] = round(float(np.median(off)), 2) if off else None
    return out


def overlay(image: np.ndarray, camera: PinholeCamera, before, after, instruments: dict,
            renderer: KinematicsRenderer | None = None) -> np.ndarray:
    """The frame with the outlines of the rendered parts: logged kinematics in red, calibrated in green (RGB)."""
    renderer = renderer or KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    out = np.ascontiguousarray(image[..., :3]).copy()
    for kin, colour in ((before, (255, 60, 60)), (after, (60, 255, 60))):
        lab = renderer.render_frame(camera, kin, instruments).labels
        for k in (1, 2, TIP_ID):
            cs, _ = cv2.findContours((lab == k).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, cs, -1, colour, 2 if k == TIP_ID else 1)
    return out


def camera_error(estimate: Pose, truth: Pose) -> tuple[float, float]:
    """(mm, degrees) between two hand-eye corrections ``E`` (poses in the logged camera frame)."""
    d = estimate.inverse() @ truth
    return float(1000 * np.linalg.norm(d.position)), float(np.rad2deg(d.rotation.magnitude()))


# ---------------------------------------------------------------------------------------------------
# a procedure of a dataset
# ---------------------------------------------------------------------------------------------------
@dataclass
class CalibrationResult:
    calibration: Calibration  #: with its meta (frames, report, provenance): what the file holds
    fit: CalibrationFit
    chosen: list[int]  #: frame indices calibrated from
    held_out: list[int]  #: labelled frame indices scored
    held_out_rows: list[dict]


def _logged(proc, index: int):
    return proc.frame_kinematics(proc.record(index).timestamp_s, logged=True)


def calibrate_procedure(dataset, procedure: str, frames: int | None = None, window: int | None = None,
                        segment=None, config: CalibrationConfig | None = None, held_out: list[int] | None = None,
                        source: str = "labels", progress: bool | None = None,
                        drift: DriftPrior | None = None) -> CalibrationResult:
    """Calibrate one procedure of a read dataset from ``frames`` frames chosen among its first ``window`` (default:
    all): their LabelMe labels, or ``segment(frame)`` (a label map of the frame, e.g. a network's). Scores the
    logged and the calibrated kinematics on the ``held_out`` labelled frames (default: every labelled frame not
    chosen). ``source`` names the segmentation in the file; ``drift``: as in :func:`calibrate_frames`."""
    from tipseg.data.fingerprint import dataset_identity
    from tipseg.data.splits import check_procedures
    from tipseg.progress import track
    from tipseg.provenance import provenance

    cfg = config or CalibrationConfig()
    n = frames or cfg.frames
    check_procedures(dataset, [procedure])
    proc = dataset.procedures[procedure]
    if not proc.has_kinematics:
        raise TipsegError(f"procedure {procedure} has no kinematics to calibrate (an image-only procedure)",
                          proc.folder)
    cam = proc.camera_left
    candidates = list(range(len(proc.frames)))[: window or None]
    kins, segs, idx = [], [], []
    for i in track(candidates, f"reading {procedure}", enabled=progress):
        fr = proc.load_frame(i, load_left=segment is not None, load_right=False)
        seg = segment(fr) if segment is not None else fr.labels
        if seg is None:
            continue
        kins.append(_logged(proc, i))
        segs.append(seg)
        idx.append(i)
    if not idx:
        raise TipsegError(f"procedure {procedure}: no labelled frame among the first {len(candidates)} to calibrate "
                          "from (label some in LabelMe, or give --checkpoint to use a network's segmentation)",
                          proc.folder)
    tip_px = [int((np.asarray(s) == TIP_ID).sum()) if np.asarray(s).ndim == 2 else
              int((CorrectionFitter.labels_of(s) == TIP_ID).sum()) for s in segs]
    chosen_pos, reasons = select_frames(kins, tip_px, n, cfg.min_tip_px)
    if not chosen_pos:
        raise TipsegError(f"procedure {procedure}: no frame among the {len(idx)} read shows a tip ({cfg.min_tip_px} "
                          "or more tip pixels); nothing to calibrate from", proc.folder)
    instruments = dataset.instrument_models()
    all_kin = [_logged(proc, i) for i in range(len(proc.frames))]
    chosen = [idx[p] for p in chosen_pos]
    times = [proc.record(i).timestamp_s for i in chosen]
    fit = calibrate_with_latency(cam, lambda dt: shifted_kinematics(proc.kinematics, times, dt),
                                 [segs[p] for p in chosen_pos], instruments, cfg, procedure=procedure,
                                 pivot_kinematics=all_kin, drift=drift)
    if held_out is None:
        held_out = [i for i in range(len(proc.frames)) if i not in chosen and proc.record(i).label is not None]
    rows, hk, hl, hi, ht = [], [], [], [], []
    for i in held_out:
        fr = proc.load_frame(i, load_left=False, load_right=False)
        if fr.labels is not None:
            hk.append(_logged(proc, i))
            hl.append(fr.labels)
            hi.append(fr.instances)
            ht.append(proc.record(i).timestamp_s)
    rows = score_frames(cam, hk, hl, hi, instruments, fit.calibration,
                        calibrated_from=shifted_kinematics(proc.kinematics, ht, fit.calibration.latency_s))
    frames_meta = [{"frame": proc.record(idx[r["position"]]).frame_id, "index": idx[r["position"]],
                    **{k: v for k, v in r.items() if k != "position"}} for r in reasons]
    identity = dataset_identity(dataset)
    meta = {"source": source, "dataset": str(dataset.root), **identity,
            "frames": {"chosen": [proc.record(i).frame_id for i in chosen], "candidates": frames_meta},
            "pivots": {a: {"point_m": [round(float(x), 6) for x in p.point], "rms_mm": round(1000 * p.rms_m, 3),
                           "shaft_spread_deg": round(p.spread_deg, 2), "frames": p.frames}
                       for a, p in sorted(fit.pivots.items())},
            "report": {"fit_cost_per_frame_before": round(fit.cost_before, 4),
                       "fit_cost_per_frame_after": round(fit.cost_after, 4), "evaluations": fit.evaluations,
                       "seconds": round(fit.seconds, 2), "held_out": summarise_scores(rows),
                       "held_out_frames": [proc.record(i).frame_id for i in held_out]},
            "observability": fit.observability, "rcm_check": fit.rcm_check, "latency_search": fit.latency}
    if proc.static_camera is not None:  # camera.yaml's pose, corrected
        meta["camera_yaml_pose"] = [float(f"{x:.9g}") for x in (proc.static_camera @ fit.calibration.camera).as_row()]
    meta["drift_prior"] = drift.as_dict() if drift is not None else None
    meta["provenance"] = provenance(cfg.model_dump(mode="json") | {"drift": meta["drift_prior"]}, cfg.seed) | identity
    cal = Calibration(procedure, fit.calibration.camera, fit.calibration.arms, fit.calibration.camera_sigma, meta,
                      fit.calibration.drift, fit.calibration.latency_s)
    return CalibrationResult(cal, fit, chosen, held_out, rows)


def write_outputs(result: CalibrationResult, out, dataset, procedure: str, overlay_frames: int = 3) -> list:
    """The calibration file ``out``, and beside it ``<out>.report.md`` (residuals before and after, the frames,
    the RCM check, observability) and ``<out>.overlay.png`` (renders of the logged and the calibrated
    kinematics over held-out frames). Each file whole or not at all."""
    from pathlib import Path

    from tipseg.atomic import write_png_atomic, write_text_atomic
    from tipseg.correction.calibration_model import write_calibration

    out = Path(out)
    report, picture = report_paths(out)
    write_calibration(out, result.calibration)
    proc = dataset.procedures[procedure]
    instruments = dataset.instrument_models()
    picks = result.held_out[:: max(1, len(result.held_out) // overlay_frames)][:overlay_frames] or result.chosen[:1]
    tiles = []
    for i in picks:
        fr = proc.load_frame(i, load_right=False)
        k = _logged(proc, i)
        kc = shifted_kinematics(proc.kinematics, [proc.record(i).timestamp_s], result.calibration.latency_s)[0]
        tiles.append(overlay(fr.left, proc.camera_left, k, result.calibration.apply(kc), instruments))
    write_png_atomic(picture, cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR))
    write_text_atomic(report, report_markdown(result, picture.name, [proc.record(i).frame_id for i in picks]))
    return [out, report, picture]


def report_paths(out):
    from pathlib import Path

    out = Path(out)
    return out.with_name(out.name + ".report.md"), out.with_name(out.name + ".overlay.png")


def report_markdown(result: CalibrationResult, picture: str, picked: list[str]) -> str:
    cal, m = result.calibration, result.calibration.meta
    rep, h = m["report"], m["report"]["held_out"]
    d = cal.to_dict()
    lines = [f"# Calibration of {cal.procedure}", "",
             (f"From {len(result.chosen)} frames ({m['source']}); dataset {m['dataset']} (fingerprint "
             f"{m['dataset_fingerprint']}, generator version {m['generator_version']})."), "",
             (f"Hand-eye correction: {d['camera']['rotation_deg']:.3f} degrees, {d['camera']['translation_mm']:.2f} mm "
             f"(sigma {d['camera'].get('sigma', {})})" + (f" at t = {d['camera_drift']['t_ref_s']} s; its drift over "
             f"the window {d['camera_drift']['window_s']} s: {d['camera_drift']['rotation_deg_over_window']} degrees, "
             f"{d['camera_drift']['translation_mm_over_window']} mm ({d['camera_drift']['beyond']} beyond it)"
             if "camera_drift" in d else " (constant: no drift term)") + "."), "",
             (f"Kinematics latency: {m['latency_search']['estimate_ms']:g} ms (searched "
              f"{m['latency_search']['searched_ms']} ms in steps of {m['latency_search']['step_ms']:g}; mean tip IoU "
              f"{m['latency_search']['tip_iou_at_0']} at 0 ms, {m['latency_search']['tip_iou_at_estimate']} there)."
              if m.get("latency_search") else "Kinematics latency: not estimated (latency_ms 0, or fewer frames than latency_min_frames): read at "
              "each frame's time."), "",
             "| held-out frames | tip IoU | median tip offset (px) |", "|---|---|---|",
             f"| logged kinematics ({h['frames']} frames) | {h['tip_iou_before']} | {h['tip_offset_px_before_median']} |",
             f"| calibrated | {h['tip_iou_after']} | {h['tip_offset_px_after_median']} |", "",
             (f"Fit cost per frame (work px^2, soft-L1): {rep['fit_cost_per_frame_before']} -> "
             f"{rep['fit_cost_per_frame_after']} ({rep['evaluations']} evaluations, {rep['seconds']} s)."), "",
             f"![logged (red) and calibrated (green) renders on held-out frames {', '.join(picked)}]({picture})", "",
             "## Per arm", ""]
    for a, t in d["arms"].items():
        lines.append(f"- {a}: " + ", ".join(f"{k} {v}" for k, v in t.items() if k not in ("sigma",)))
    lines += ["", "## RCM check", ""]
    if m["rcm_check"]["flagged"]:
        lines += [f"- **{f['message']}** ({f['disagree_mm']} mm, sigma {f['sigma_mm']} mm)" for f in m["rcm_check"]["flagged"]]
    else:
        lines.append("- the arms' pivots agree (a shift common to every arm cannot be told from the hand-eye)")
    o = m["observability"]
    lines += ["", "## Observability", "", f"- set by the prior, not the images: {o['set_by_prior'] or 'none'}",
              f"- weakest combination: {o['weakest_direction']}",
              f"- strongest camera-arm correlations: {o['camera_arm_correlations'][:3]}", "", "## Frames", ""]
    lines += [f"- {f['frame']}: {f['why']} (tip {f['tip_px']} px" +
              (f", {f['nearest_chosen_mm']} mm from the nearest chosen" if f.get("nearest_chosen_mm") else "") + ")"
              for f in m["frames"]["candidates"]]
    return "\n".join(lines) + "\n"


class OnlineCalibration:
    """A calibration kept up to date over a sliding window of a stream's frames: :meth:`add` each frame's logged
    kinematics and segmentation; every ``every`` frames (once ``min(window, every)`` are in) the terms are
    estimated again over the last ``window`` frames, from the current estimate, and :attr:`calibration` is
    replaced. The pivots come from every frame seen so far."""

    def __init__(self, instruments: dict, window: int = 20, every: int = 10, config: CalibrationConfig | None = None,
                 drift: DriftPrior | None = None):
        from collections import deque

        self.instruments, self.window, self.every, self.drift = instruments, window, every, drift
        self.config = config or CalibrationConfig()
        self.calibration: Calibration | None = None
        self._frames: deque = deque(maxlen=window)
        self._seen: list = []
        self._count = 0
        self.history: list[dict] = []  #: one row per update: frames seen, seconds, the hand-eye estimate

    def add(self, camera: PinholeCamera, kinematics, segmentation) -> bool:
        """Take one frame (logged kinematics); True when the calibration was updated."""
        self._frames.append((kinematics, CorrectionFitter.labels_of(segmentation)))
        self._seen.append(kinematics)
        self._count += 1
        if self._count % self.every or len(self._frames) < min(self.window, self.every):
            return False
        names = sorted({a for k in self._seen for a in k.arms})
        if any(sum(n in k.arms for k in self._seen) < 2 for n in names):
            return False  # an arm's pivot needs two of its frames
        ks, segs = zip(*self._frames, strict=True)
        fit = calibrate_frames(camera, list(ks), list(segs), self.instruments, self.config,
                               pivot_kinematics=self._seen, init=self.calibration, drift=self.drift)
        self.calibration = fit.calibration
        self.history.append({"frames_seen": self._count, "window": len(ks), "seconds": round(fit.seconds, 2),
                             "hand_eye": Correction.camera_vector(fit.calibration.camera).tolist()})
        return True
