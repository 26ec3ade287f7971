"""Fit a kinematics correction to a part segmentation (docs/correction.md).

Rendered surface points ``X`` (part-local, taken where the current render's rays hit each arm's parts: on
each part's outline and, fewer, inside it) are projected through the corrected chain and camera
(tipseg.correction.parameters):

    p(X) = R_c^T (q(X) - t_c),   q(X) = tau + B_R Rot(omega) b(X) + B_t,   uv = pi(p)

with ``b(X)`` the point in base-frame coordinates (through the wrist-pitch and wrist-yaw rotations for wrist
and tip points; a jaw point also turns about the yaw axis by -/+ half the change of the jaw opening). The
cost is a two-way Chamfer distance per part ``k`` between the render and the segmentation ``S``, plus
Gaussian priors ``||theta / sigma||^2`` that keep the correction small:

    E = 1/N1 sum_i rho(D_k(uv_i)^2) + 1/N2 sum_j rho(|uv_nn(j) - s_j|^2) + w sum (theta / sigma)^2

``D_k`` is the distance transform of ``S == k``, taken at every rendered point (outline and inside);
``s_j`` a pixel of the outline of ``S == k`` and ``uv_nn(j)`` the rendered *outline* point of part ``k``
nearest it; ``rho`` the Huber loss (IRLS weights). The first term pulls the render onto the
segmentation, the second stops it shrinking into it (moving the camera back would fit term one alone).
Both ends of the second term lie on outlines, densely sampled, so it is near zero at the right pose.
Minimised by Levenberg-Marquardt on the manifold: every update is a right perturbation of the current
rotations, with analytic Jacobians (the derivative of a rotated point ``R Exp(d) x`` is ``-R [x]_x``, of a
joint angle ``axis x point``, of ``pi`` the pinhole's 2x3). Written by hand because scipy's least_squares
works on vector spaces and would need these same Jacobians plus a chart; the whole fit is a few small
dense solves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tipseg.config import CorrectionConfig, RenderConfig
from tipseg.correction.parameters import ArmCorrection, Correction
from tipseg.geometry import PinholeCamera, Pose
from tipseg.instruments.model import hinge_opening, logged_jaw
from tipseg.instruments.shapes import rot_z
from tipseg.parts import PART_IDS, PARTS, TIP_ID
from tipseg.render import ArmState, KinematicsRenderer

#: per-arm parameters: omega (3), tau (3), wrist pitch, wrist yaw, jaw
ARM_PARAMS = 9


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices ``[v]_x`` (``[v]_x w = v x w``)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _exp(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (OpenCV's Rodrigues: the solver calls it per step and arm, where
    scipy's Rotation round trips cost milliseconds)."""
    return cv2.Rodrigues(np.asarray(v, dtype=np.float64))[0]


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].ravel()


def _ez_cross(r: np.ndarray) -> np.ndarray:
    """``e_z x r`` for (N, 3) r."""
    return np.stack([-r[:, 1], r[:, 0], np.zeros(len(r))], axis=1)


def _ex_cross(r: np.ndarray) -> np.ndarray:
    """``e_x x r`` for (N, 3) r."""
    return np.stack([np.zeros(len(r)), -r[:, 2], r[:, 1]], axis=1)


@dataclass
class FitResult:
    correction: Correction
    cost_before: float
    cost_after: float
    iterations: int
    points: int  #: rendered points used (last round)
    seg_points: int  #: segmented points kept after the gate (last round)
    notes: list[str] = field(default_factory=list)


@dataclass
class FitTarget:
    """A segmentation prepared for fitting: the work camera, the labels at its size, per part the distance
    transform and its gradient ((H, W, 3) float32)."""

    camera: PinholeCamera
    labels: np.ndarray
    dts: dict[int, np.ndarray]


@dataclass
class _ArmPoints:
    """Part-local points of one arm, and the logged chain in the logged camera frame."""

    name: str
    part: np.ndarray  #: (N,) part id 1..3
    X: np.ndarray  #: (N, 3) part-local coordinates
    outline: np.ndarray  #: (N,) True where the point lies on its part's rendered outline
    B: np.ndarray  #: 4x4 base pose in the logged camera frame
    Qw: np.ndarray  #: 4x4 B^-1 W (logged)
    Qt: np.ndarray  #: 4x4 W^-1 T (logged)
    hinge: np.ndarray  #: (N,) +1 upper jaw, -1 lower jaw, 0 not on a hinged jaw
    jaw0: float  #: the logged jaw opening (the renderer's default when the log has none)
    jaw_sampled: float  #: the jaw correction the points were sampled under


class _State:
    """The correction being fitted: camera (R_c, t_c), per arm (Rot(omega), tau, pitch, yaw, jaw); rotation
    vectors are kept beside the matrices for the priors."""

    def __init__(self, corr: Correction, names: list[str]):
        self.rc = corr.camera.rotation.as_rotvec()
        self.Rc = corr.camera.rotation.as_matrix()
        self.tc = np.asarray(corr.camera.position, dtype=np.float64).copy()
        self.arms = {}
        for n in names:
            c = corr.arms.get(n, ArmCorrection())
            rv = np.asarray(c.omega, dtype=np.float64)
            self.arms[n] = [Rotation.from_rotvec(rv).as_matrix(), rv.copy(), np.asarray(c.tau, float).copy(),
                            float(c.wrist_pitch), float(c.wrist_yaw), float(c.jaw)]

    def step(self, delta: np.ndarray, names: list[str]) -> _State:
        s = _State.__new__(_State)
        s.Rc = self.Rc @ _exp(delta[0:3])
        s.rc, s.tc = _log(s.Rc), self.tc + delta[3:6]
        s.arms = dict(self.arms)
        for k, n in enumerate(names):
            d = delta[6 + ARM_PARAMS * k: 6 + ARM_PARAMS * (k + 1)]
            Ra, _, tau, p, y, jaw = self.arms[n]
            Rn = Ra @ _exp(d[0:3])
            s.arms[n] = [Rn, _log(Rn), tau + d[3:6], p + d[6], y + d[7], jaw + d[8]]
        return s

    def vector(self, names: list[str]) -> np.ndarray:
        v = [self.rc, self.tc]
        for n in names:
            _, rv, tau, p, y, jaw = self.arms[n]
            v += [rv, tau, [p, y, jaw]]
        return np.concatenate(v)

    def correction(self, names: list[str]) -> Correction:
        cam = Pose(self.tc, Rotation.from_rotvec(self.rc).as_quat())
        arms = {n: ArmCorrection(tuple(rv), tuple(tau), p, y, jaw) for n, (_, rv, tau, p, y, jaw) in self.arms.items()}
        return Correction(cam, arms)


def _project(state: _State, arms: list[_ArmPoints], cam: PinholeCamera, n_params: int, jacobian: bool = True
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(uv (N, 2), z (N,), J (N, 2, n_params))`` of every point under ``state`` (``J`` None unless
    ``jacobian``: a trial step of the solver needs only the cost)."""
    uvs, zs, Js = [], [], []
    RcT = state.Rc.T
    for k, a in enumerate(arms):
        Rw, _, tau, pitch, yaw, jaw = state.arms[a.name]
        X = a.X
        n = len(X)
        b = X.copy()
        wrist_or_tip = a.part >= PART_IDS["wrist"]
        tip = a.part == TIP_ID
        Rz = rot_z(pitch)[:3, :3]
        QwR, Qwt, QtR, Qtt = a.Qw[:3, :3], a.Qw[:3, 3], a.Qt[:3, :3], a.Qt[:3, 3]
        w = X.copy()
        if tip.any():
            # a jaw point turns about the tip frame's x by the wrist yaw and by -/+ half the change of the opening
            # (opened from the points' own, clamped at closed as the renderer does)
            h = a.hinge[tip]
            angle = yaw - h / 2 * (hinge_opening(a.jaw0 + jaw) - hinge_opening(a.jaw0 + a.jaw_sampled))
            ca, sa, Xt = np.cos(angle), np.sin(angle), X[tip]
            ax = np.stack([Xt[:, 0], ca * Xt[:, 1] - sa * Xt[:, 2], sa * Xt[:, 1] + ca * Xt[:, 2]], axis=1)
            w[tip] = ax @ QtR.T + Qtt
        r = w[wrist_or_tip] @ Rz.T
        b[wrist_or_tip] = r @ QwR.T + Qwt
        M = a.B[:3, :3] @ Rw
        q = tau + b @ M.T + a.B[:3, 3]
        p = (q - state.tc) @ RcT.T  # = R_c^T (q - t_c)
        z = p[:, 2]
        zs_safe = np.where(z > 1e-4, z, 1e-4)
        uv = np.stack([cam.fx * p[:, 0] / zs_safe + cam.cx, cam.fy * p[:, 1] / zs_safe + cam.cy], axis=1)
        if cam.distorted:
            uv = cam.project(p)[0]
        uvs.append(uv)
        zs.append(z)
        if not jacobian:
            continue
        J_local = np.zeros((n, 3, 3))  # d b / d (wrist pitch, wrist yaw, jaw), base-frame coordinates
        J_local[wrist_or_tip, :, 0] = _ez_cross(r) @ QwR.T
        if tip.any():
            # d w / d yaw = Qt_R (e_x x (Rx X)); the jaw turns its points about the same axis, by -h/2 as much
            J_local[tip, :, 1] = _ex_cross(ax) @ QtR.T @ Rz.T @ QwR.T
            J_local[tip, :, 2] = J_local[tip, :, 1] * (-h / 2 * float(a.jaw0 + jaw > 0))[:, None]
        # d p / d (camera rotation, camera translation, omega, tau, wrist pitch, wrist yaw, jaw): this arm's
        # points depend on the camera's 6 parameters and their own arm's 9 only
        Jb = np.empty((n, 3, 6 + ARM_PARAMS))
        N = RcT @ M  # a rotation: N [b]_x = [N b]_x N
        c = b @ N.T
        Jb[:, :, 0:3] = _skew(p)  # camera rotation: [p]_x
        Jb[:, :, 3:6] = -RcT  # camera translation
        Jb[:, :, 6:9] = (_skew(-c).reshape(-1, 3) @ N).reshape(n, 3, 3)  # omega: -N [b]_x = -[c]_x N
        Jb[:, :, 9:12] = RcT  # tau
        Jb[:, :, 12] = J_local[:, :, 0] @ N.T  # wrist pitch
        Jb[:, :, 13] = J_local[:, :, 1] @ N.T  # wrist yaw
        Jb[:, :, 14] = J_local[:, :, 2] @ N.T  # jaw
        # the pinhole's 2x3 Jacobian [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]], applied row by row
        iz = 1.0 / zs_safe
        du = (cam.fx * iz)[:, None] * Jb[:, 0] - (cam.fx * p[:, 0] * iz**2)[:, None] * Jb[:, 2]
        dv = (cam.fy * iz)[:, None] * Jb[:, 1] - (cam.fy * p[:, 1] * iz**2)[:, None] * Jb[:, 2]
        J = np.zeros((n, 2, n_params))
        o = 6 + ARM_PARAMS * k
        J[:, 0, 0:6], J[:, 0, o:o + ARM_PARAMS] = du[:, 0:6], du[:, 6:]
        J[:, 1, 0:6], J[:, 1, o:o + ARM_PARAMS] = dv[:, 0:6], dv[:, 6:]
        Js.append(J)
    if not uvs:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2, n_params)) if jacobian else None
    return np.concatenate(uvs), np.concatenate(zs), np.concatenate(Js) if jacobian else None


def outline(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` with a 8-neighbour outside it; the image border does not count as outside,
    so a part cut by the frame has no outline there, in the render as in the segmentation."""
    m = mask.astype(np.uint8)
    inner = cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    return (m == 1) & (inner == 0)


def _pick(mask: np.ndarray, cap: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of up to ``cap`` pixels of ``mask``, drawn without replacement."""
    v, u = np.nonzero(mask)
    if len(u) > cap:
        pick = rng.choice(len(u), cap, replace=False)
        v, u = v[pick], u[pick]
    return v, u


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample an (H, W, C) float32 image at continuous pixel coordinates (pixel centres at +0.5), bilinear,
    clamped to the border: ``(N, C)`` (OpenCV's remap, one call for all channels)."""
    if len(uv) == 0:
        return np.zeros((0, img.shape[2]), np.float32)
    m = (uv.astype(np.float32) - np.float32(0.5)).reshape(-1, 1, 2)
    out = cv2.remap(img, m, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(uv), -1)


class _Problem:
    """One round's least-squares problem: fixed rendered points, segmentation and priors."""

    def __init__(self, fitter: CorrectionFitter, cam: PinholeCamera, arms: list[_ArmPoints], dts: dict,
                 seg: dict[int, np.ndarray], state: _State, prior_mu: np.ndarray):
        cfg = self.cfg = fitter.config
        self.cam, self.arms, self.dts = cam, arms, dts
        self.names = [a.name for a in arms]
        self.n_params = 6 + ARM_PARAMS * len(arms)
        self.part = np.concatenate([a.part for a in arms])
        self.outline = np.concatenate([a.outline for a in arms])
        uv0, _, _ = _project(state, arms, cam, self.n_params, jacobian=False)
        self.seg = fitter._gate(seg, uv0, self.part)
        # rendered points with no segmented pixel of their part within gate_px: a part the network missed
        self.usable = np.zeros(len(self.part), bool)
        for k, dgg in dts.items():
            m = self.part == k
            self.usable[m] = _bilinear(dgg, uv0[m])[:, 0] <= cfg.gate_px
        self.sigma = np.concatenate([fitter._cam_sigma] + [fitter._arm_sigma] * len(arms))
        self.mu = np.concatenate([prior_mu, np.zeros(ARM_PARAMS * len(arms))])

    def residuals(self, st: _State, with_jacobian: bool = True):
        """``(r, J, w)``: the data residuals (pixels) under ``st``, their Jacobian (right perturbations, as
        :meth:`_State.step` takes them; None unless ``with_jacobian``) and their weights (1/N1, 1/N2). The layout
        is fixed for the problem (its usable rendered points, then its gated segmentation points), so a caller
        may stack the residuals of several frames: a point that falls outside the image (or behind the camera)
        has residual, Jacobian row and weight 0."""
        _cfg, cam, part, n_params = self.cfg, self.cam, self.part, self.n_params
        uv, z, J = _project(st, self.arms, cam, n_params, jacobian=with_jacobian)
        res, jac, wts = [], [], []
        # term 1: rendered points onto the segmentation's distance transforms
        inside = (z > 1e-3) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        inside &= self.usable
        n1 = max(int(sum(((part == k) & inside).sum() for k in self.dts)), 1)
        for k, dgg in self.dts.items():
            m = (part == k) & self.usable
            if not m.any():
                continue
            ok = inside[m]
            sample = _bilinear(dgg, uv[m]).astype(np.float64) * ok[:, None]
            res.append(sample[:, 0])
            if with_jacobian:
                jac.append(np.einsum("ni,nik->nk", sample[:, 1:3], J[m]))
            wts.append(ok / n1)
        # term 2: the segmentation's outline pixels onto the nearest rendered outline point of their part
        n2 = max(sum(len(v) for v in self.seg.values()), 1)
        for k, s in self.seg.items():
            m = np.flatnonzero((part == k) & self.outline)
            if len(s) == 0 or len(m) == 0:
                continue
            front = z[m] > 1e-3
            if not front.any():
                res.append(np.zeros(2 * len(s)))
                wts.append(np.zeros(2 * len(s)))
                if with_jacobian:
                    jac.append(np.zeros((2 * len(s), n_params)))
                continue
            m = m[front]
            _, nn = cKDTree(uv[m]).query(s)
            idx = m[nn]
            res.append((uv[idx] - s).ravel())
            if with_jacobian:
                jac.append(J[idx].reshape(-1, n_params))
            wts.append(np.full(2 * len(s), 1.0 / n2))
        r = np.concatenate(res) if res else np.zeros(0)
        w = np.concatenate(wts) if wts else np.zeros(0)
        Jm = (np.concatenate(jac) if jac else np.zeros((0, n_params))) if with_jacobian else None
        return r, Jm, w

    def evaluate(self, st: _State, with_jacobian: bool = True):
        """``(cost, H, g)``: the robust cost, and its Gauss-Newton Hessian and gradient (halved)."""
        cfg = self.cfg
        r, Jm, w = self.residuals(st, with_jacobian)
        a, hub = np.abs(r), cfg.huber_px
        rho = np.where(a <= hub, a**2, 2 * hub * a - hub**2)
        pr = (st.vector(self.names) - self.mu) / self.sigma * np.sqrt(cfg.prior_weight)
        cost = float((w * rho).sum() + (pr**2).sum())
        if not with_jacobian:
            return cost, None, None
        W = w * np.where(a <= hub, 1.0, hub / np.maximum(a, 1e-12))  # IRLS weights of the Huber loss
        H = Jm.T @ (Jm * W[:, None]) + np.diag(cfg.prior_weight / self.sigma**2)
        g = Jm.T @ (W * r) + pr * np.sqrt(cfg.prior_weight) / self.sigma
        return cost, H, g

    def solve(self, state: _State) -> tuple[_State, float, float, int]:
        """Levenberg-Marquardt: ``(state, cost at the start, cost at the end, iterations)``.

        An iteration's first trial step is evaluated with its Jacobian, which is kept if the step is taken
        (most are); after a rejected step the retries are evaluated for their cost only."""
        cost, H, g = self.evaluate(state)
        cost0, lam, its = cost, 1e-3, 0
        for _ in range(self.cfg.iterations):
            its += 1
            accepted = None
            for attempt in range(6):
                try:
                    delta = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                cand = state.step(delta, self.names)
                trial = self.evaluate(cand, with_jacobian=attempt == 0)
                if trial[0] < cost:
                    accepted, lam = (cand, trial), max(lam / 3, 1e-6)
                    break
                lam *= 10
            if accepted is None:
                break
            previous = cost
            state, (cost, H, g) = accepted
            if H is None:
                cost, H, g = self.evaluate(state)
            if previous - cost < 1e-4 * max(previous, 1e-9):
                break
        return state, cost0, cost, its


_BLAS = None


def _one_blas_thread():
    """A context in which every BLAS library of the process (numpy's, scipy's, OpenCV's OpenBLAS) runs on one
    thread (threadpoolctl).

    The fit's products are small (a few hundred residuals by 9 parameters per arm), so more threads do not
    speed them up, and multi-threaded OpenBLAS keeps its workers spinning after each call, taking the
    cores from the torch and Open3D threads that run next. Measured on the 2-core machine: in the closed
    loop the network's pass after the correction took 1.4-2x the pass before it, and the same with one
    BLAS thread (docs/correction.md)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


class CorrectionFitter:
    """``fitter.fit(camera, kinematics, instruments, segmentation)`` -> :class:`FitResult`.

    ``segmentation``: (H, W) part labels (0-3) of the frame, at any size of the camera's aspect, or
    (4, H, W) / (H, W, 4) probabilities (argmax taken).
    """

    def __init__(self, config: CorrectionConfig | None = None, renderer: KinematicsRenderer | None = None):
        self.config = config or CorrectionConfig()
        self.renderer = renderer or KinematicsRenderer(RenderConfig(decimation=self.config.decimation, scale=1))
        c = self.config
        deg, mm = np.deg2rad, 1e-3
        self._cam_sigma = np.array([deg(c.camera_rotation_deg)] * 3 + [c.camera_translation_mm * mm] * 3)
        self._arm_sigma = np.array([deg(c.arm_tilt_deg)] * 2 + [deg(c.arm_roll_deg)] + [c.arm_translation_mm * mm] * 3
                                   + [deg(c.wrist_deg)] * 2 + [deg(c.jaw_deg)])

    # ------------------------------------------------------------------------------------------------
    def work_camera(self, camera: PinholeCamera) -> PinholeCamera:
        return camera.scaled(min(1.0, self.config.work_width / camera.width))

    @staticmethod
    def labels_of(segmentation: np.ndarray) -> np.ndarray:
        s = np.asarray(segmentation)
        if s.ndim == 3:
            s = s.argmax(axis=0) if s.shape[0] == 4 else s.argmax(axis=-1)
        return s.astype(np.uint8)

    def fit(self, camera: PinholeCamera, kinematics, instruments: dict, segmentation: np.ndarray,
            init: Correction | None = None, camera_prior: Pose | None = None) -> FitResult:
        """Fit the correction; ``init`` warm-starts it, ``camera_prior`` centres the camera prior (default:
        no correction). BLAS runs on one thread meanwhile (:func:`_one_blas_thread`)."""
        with _one_blas_thread():
            return self._fit(camera, kinematics, instruments, segmentation, init, camera_prior)

    def target(self, camera: PinholeCamera, segmentation: np.ndarray) -> FitTarget:
        """The segmentation at the work size, with each part's distance transform (and its gradient)."""
        cam = self.work_camera(camera)
        labels = cv2.resize(self.labels_of(segmentation), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
        dts = {}
        for k in PART_IDS.values():
            if (labels == k).any():
                d = cv2.distanceTransform((labels != k).astype(np.uint8), cv2.DIST_L2, 5)
                gy, gx = np.gradient(d)
                dts[k] = np.dstack([d, gx, gy]).astype(np.float32)  # distance and its gradient
        return FitTarget(cam, labels, dts)

    def problem(self, target: FitTarget, kinematics, instruments: dict, corr: Correction, rng: np.random.Generator,
                prior_mu: np.ndarray | None = None) -> _Problem | None:
        """One round's least-squares problem: points rendered under ``corr`` against ``target`` (None when no
        instrument is in view of the render). Shared by the per-frame fit and the calibration over many frames
        (tipseg.correction.calibration), which stacks the problems' :meth:`_Problem.residuals`."""
        names = sorted(kinematics.arms)
        arms = self._sample(target.camera, kinematics, instruments, corr, rng)
        if not arms:
            return None
        return _Problem(self, target.camera, arms, target.dts, self._seg_points(target.labels, rng), _State(corr, names),
                        np.zeros(6) if prior_mu is None else prior_mu)

    def _fit(self, camera, kinematics, instruments, segmentation, init, camera_prior) -> FitResult:
        cfg = self.config
        target = self.target(camera, segmentation)
        names = sorted(kinematics.arms)
        state = _State(init or Correction(), names)
        prior_mu = Correction.camera_vector(camera_prior) if camera_prior is not None else np.zeros(6)
        rng = np.random.default_rng(cfg.seed)
        notes: list[str] = []
        cost0, cost, iterations = None, float("nan"), 0
        n_pts = n_seg = 0
        for _round in range(cfg.rounds):
            problem = self.problem(target, kinematics, instruments, state.correction(names), rng, prior_mu)
            if problem is None:
                notes.append("no instrument in view of the render: nothing to fit")
                break
            n_pts, n_seg = int(problem.usable.sum()), sum(len(v) for v in problem.seg.values())
            state, c0, cost, its = problem.solve(state)
            cost0 = c0 if cost0 is None else cost0
            iterations += its
        return FitResult(state.correction(names), float(cost0 if cost0 is not None else 0.0), float(cost), iterations,
                         n_pts, n_seg, notes)

    # ------------------------------------------------------------------------------------------------
    def _sample(self, cam: PinholeCamera, kinematics, instruments: dict, corr: Correction,
                rng: np.random.Generator) -> list[_ArmPoints]:
        """Rendered surface points per arm and part, in part-local coordinates, under ``corr``: up to
        ``contour_points_per_part`` on the part's outline in the render, ``points_per_part`` inside it."""
        k_corr = corr.apply(kinematics)
        names = sorted(kinematics.arms)
        states = [ArmState(instruments[k_corr.arms[n].instrument_type], k_corr.arms[n].parts, k_corr.arms[n].jaw)
                  for n in names]
        res = self.renderer.render(cam, k_corr.camera, states)
        depth, labels, arm_ids = res.depth, res.labels, res.arm_ids
        have = np.isfinite(depth) & (labels > 0)
        out = []
        C0 = kinematics.camera.inverse()
        for i, n in enumerate(names):
            arm_log = kinematics.arms[n]
            B, W, T = ((C0 @ arm_log.parts[p]).matrix for p in PARTS)
            parts, Xs, outlines = [], [], []
            for part, k in PART_IDS.items():
                region = have & (labels == k) & (arm_ids == i)
                if not region.any():
                    continue
                edge = outline(region)
                u, v, on_edge = [], [], []
                for mask, cap, flag in ((edge, self.config.contour_points_per_part, True),
                                        (region & ~edge, self.config.points_per_part, False)):
                    vv, uu = _pick(mask, cap, rng)
                    u.append(uu)
                    v.append(vv)
                    on_edge.append(np.full(len(uu), flag))
                u, v = np.concatenate(u), np.concatenate(v)
                rays = cam.pixel_rays(pixels=np.stack([u, v], axis=1))[:, 3:].astype(np.float64)
                p_cam = rays * depth[v, u][:, None]  # in the corrected camera's frame
                T_part = (k_corr.camera.inverse() @ k_corr.arms[n].parts[part]).matrix  # corrected, camera frame
                X = (p_cam - T_part[:3, 3]) @ T_part[:3, :3]  # part-local
                Xs.append(X)
                parts.append(np.full(len(X), k))
                outlines.append(np.concatenate(on_edge))
            if Xs:
                part_of, X = np.concatenate(parts), np.concatenate(Xs)
                # which jaw a tip point lies on: the upper jaw (hinge +1) opens towards the tip frame's +y
                hinged = instruments[arm_log.instrument_type].hinged_jaws
                hinge = np.where((part_of == TIP_ID) & hinged, np.sign(X[:, 1]), 0.0)
                jaw0 = logged_jaw(arm_log.jaw)
                out.append(_ArmPoints(n, part_of, X, np.concatenate(outlines), B, np.linalg.solve(B, W),
                                      np.linalg.solve(W, T), hinge, jaw0, corr.arms.get(n, ArmCorrection()).jaw))
        return out

    def _seg_points(self, labels: np.ndarray, rng: np.random.Generator) -> dict[int, np.ndarray]:
        """Pixels of each part's outline in the segmentation, ``seg_points_per_part`` at most."""
        out = {}
        for k in PART_IDS.values():
            v, u = _pick(outline(labels == k), self.config.seg_points_per_part, rng)
            out[k] = np.stack([u + 0.5, v + 0.5], axis=1).astype(np.float64)
        return out

    def _gate(self, seg: dict[int, np.ndarray], uv: np.ndarray, part: np.ndarray) -> dict[int, np.ndarray]:
        out = {}
        for k, s in seg.items():
            m = part == k
            if len(s) == 0 or not m.any():
                out[k] = s[:0]
                continue
            d, _ = cKDTree(uv[m]).query(s)
            out[k] = s[d <= self.config.gate_px]
        return out
