"""`tipseg calibrate` (issue 21): a known hand-eye error and known joint offsets are recovered from a few
rendered frames; a wrong RCM is flagged; the terms-to-correction Jacobian is checked against central
differences; the calibration file round-trips and applies."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from tipseg.config import CalibrationConfig, RenderConfig
from tipseg.correction.calibration import (
    DriftPrior,
    calibrate_frames,
    camera_error,
    score_frames,
    summarise_scores,
)
from tipseg.correction.calibration_model import (
    ArmCalibration,
    Calibration,
    CameraDrift,
    LoggedArm,
    drift_jacobians,
    read_calibration,
    write_calibration,
)
from tipseg.correction.parameters import Correction
from tipseg.data.kinematics import ArmKinematics, FrameKinematics
from tipseg.geometry import Pose, default_endoscope_camera
from tipseg.instruments.builtin import builtin_model
from tipseg.instruments.kinematics import PSMJoints, forward_kinematics
from tipseg.instruments.scene import rcm_towards
from tipseg.render import KinematicsRenderer

#: two arms as in tipseg.instruments.scene.two_arm_scene: name, instrument, RCM, the wrist's mean position
SETUP = (("PSM1", "large_needle_driver", (-0.075, -0.03, 0.01), (-0.016, 0.004, 0.062)),
         ("PSM2", "maryland_bipolar_forceps", (0.075, -0.035, 0.012), (0.018, 0.008, 0.066)))
#: the known errors: a hand-eye error of 1.2 degrees and 4.4 mm (what the logged camera carries, in its frame)
HAND_EYE = Pose([0.001, -0.0015, 0.004], Rotation.from_rotvec(np.deg2rad(1.2) * np.array([0.6, -0.5, 0.62])
                                                               / np.linalg.norm([0.6, -0.5, 0.62])).as_quat())
#: and per arm joint offsets added to the logged joints: outer yaw, pitch (rad), insertion (m), roll, wrist pitch,
#: wrist yaw, jaw (rad)
OFFSETS = {"PSM1": np.deg2rad([0.3, -0.3, 0, 3.0, 4.0, -3.0, 5.0]) + np.array([0, 0, 0.001, 0, 0, 0, 0]),
           "PSM2": np.deg2rad([-0.2, 0.3, 0, -2.0, -3.0, 4.0, -4.0]) + np.array([0, 0, -0.0008, 0, 0, 0, 0])}


def shaft_angles(rcm: Pose, target) -> tuple[float, float]:
    u = rcm.rotation.inv().apply(np.asarray(target) - rcm.position)
    u /= np.linalg.norm(u)
    return float(np.arctan2(-u[1], u[2])), float(np.arcsin(u[0]))


def make_frames(n: int, offsets=None, hand_eye: Pose | None = None, rcm_error: dict | None = None, seed: int = 0,
                width: int = 320, height: int = 240, camera_drift=None):
    """``(camera, instruments, true kinematics, logged kinematics, labels, instances)`` of ``n`` frames: the
    instruments wander about their mean wrist positions (1.2 cm), roll and bend, the endoscope moves a few mm and
    turns about a degree; the labels are the exact render of the true kinematics; the logged kinematics carry
    ``hand_eye`` (``C_logged = C_true @ hand_eye``), the joint ``offsets`` and, per arm, an RCM displaced by
    ``rcm_error`` (metres, world). Frame ``f`` is at time ``f`` seconds; ``camera_drift`` (a rate: rad/s, m/s) makes
    the hand-eye drift linearly about the frames' mean time: the exact correction of frame f is
    ``hand_eye^-1 Exp((f - t_ref) camera_drift)`` (``C_logged = C_true @ Exp(..)^-1 @ hand_eye``)."""
    rng = np.random.default_rng(seed)
    cam = default_endoscope_camera(width, height)
    models = {m: builtin_model(m) for _, m, _, _ in SETUP}
    rcms = {name: rcm_towards(p, w) for name, _, p, w in SETUP}
    H, offsets, rcm_error = hand_eye or Pose.identity(), offsets or {}, rcm_error or {}
    truth, logged = [], []
    for f in range(n):
        C = Pose([0.004 * np.sin(f), 0.003 * np.cos(1.3 * f), -0.006 * np.sin(0.7 * f)],
                 Rotation.from_rotvec(rng.normal(size=3) * 0.02).as_quat())
        arms_t, arms_l = {}, {}
        for name, model, _, w in SETUP:
            target = np.asarray(w) + rng.uniform(-0.012, 0.012, 3) * [1, 1, 0.5]
            rcm = rcms[name]
            yaw, pitch = shaft_angles(rcm, target)
            q = np.array([yaw, pitch, float(np.linalg.norm(target - rcm.position)) + 0.0156, rng.uniform(-1.5, 1.5),
                          rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(0.2, 0.8)])
            arms_t[name] = ArmKinematics(name, model, forward_kinematics(PSMJoints(*q), rcm), q[6], float(f))
            ql = q + offsets.get(name, 0.0)
            rl = Pose(rcm.position + np.asarray(rcm_error.get(name, np.zeros(3))), rcm.rotation.as_quat())
            arms_l[name] = ArmKinematics(name, model, forward_kinematics(PSMJoints(*ql), rl), ql[6], float(f))
        truth.append(FrameKinematics(float(f), C, arms_t))
        G = Pose.identity() if camera_drift is None else Correction.camera_from_vector(
            (f - (n - 1) / 2) * np.asarray(camera_drift)).inverse()
        logged.append(FrameKinematics(float(f), C @ G @ H, arms_l))
    ren = KinematicsRenderer(RenderConfig(decimation=1, scale=1))
    labels, instances = [], []
    for k in truth:
        r = ren.render_frame(cam, k, models)
        labels.append(r.labels)
        instances.append(np.where(r.labels > 0, r.arm_ids, -1))
    return cam, models, truth, logged, labels, instances


@pytest.fixture(scope="module")
def known_case():
    frames = make_frames(6, OFFSETS, HAND_EYE)
    cam, models, _truth, logged, labels, _ = frames
    return frames, calibrate_frames(cam, logged, labels, models, CalibrationConfig(rounds=2))


def _tip_errors_mm(cal, logged, truth):
    out = []
    for k, t in zip(logged, truth, strict=True):
        kk = cal.apply(k) if cal is not None else k
        out += [1000 * np.linalg.norm(kk.in_camera(n, "tip").position - t.in_camera(n, "tip").position) for n in t.arms]
    return np.array(out)


def test_a_known_hand_eye_and_joint_offsets_are_recovered(known_case):
    (cam, models, truth, logged, labels, instances), fit = known_case
    # the hand-eye: the correction E is the inverse of what the log carries. Tolerance: the target for
    # 20 labelled frames (1 mm, 0.3 degrees); measured 0.5 mm / 0.14 degrees from 8 frames at 640x480
    mm, deg = camera_error(fit.calibration.camera, HAND_EYE.inverse())
    assert mm < 1.0 and deg < 0.3, (mm, deg)
    # the joint offsets the log added, taken off again (roll and wrist offsets of 2-4 degrees; within 1 degree, a
    # fifth of the smallest, as the per-frame fit's test asks of its wrist terms)
    a = fit.calibration.arms["PSM1"]
    assert abs(np.rad2deg(a.roll) + 3.0) < 1.0 and abs(np.rad2deg(a.wrist_pitch) + 4.0) < 1.0, (a.roll, a.wrist_pitch)
    # the wrist yaw: the log's +d is a -d turn about the tip frame's x, so its correction is +3 degrees
    assert abs(np.rad2deg(a.wrist_yaw) - 3.0) < 1.5, a.wrist_yaw
    # every tip, in the camera frame: 4-5 mm off in the log, under 1 mm calibrated (two pixels at these depths,
    # the per-frame fit's test's tolerance)
    before, after = _tip_errors_mm(None, logged, truth), _tip_errors_mm(fit.calibration, logged, truth)
    assert before.min() > 3.0 and np.median(after) < 1.0 and after.max() < 1.5, (before, after)
    s = summarise_scores(score_frames(cam, logged, labels, instances, models, fit.calibration))
    assert s["tip_iou_before"] < 0.3 and s["tip_iou_after"] > 0.75, s
    assert not fit.rcm_check["flagged"], fit.rcm_check  # the RCMs were right
    # every estimated term is reported with a standard deviation and its data share
    assert set(fit.observability["data_share"]) == set(fit.names) and np.all(np.asarray(fit.calibration.camera_sigma) > 0)
    within = fit.observability["camera_rotation_translation_correlations"]
    assert len(within) == 3 and all(w["rotation"] in ("camera_rx", "camera_ry", "camera_rz") and
                                    w["translation"] in ("camera_tx", "camera_ty", "camera_tz") for w in within)
    assert abs(within[0]["correlation"]) >= abs(within[-1]["correlation"])


#: a hand-eye drift of 0.8 degrees and 1.6 mm over 7 s (frames 0-7; twice the generator's drift magnitudes, so that
#: it is well above the tolerances below): rad/s and m/s
DRIFT_RATE = np.concatenate([np.deg2rad(0.8) / 7 * np.array([0.6, 0.0, -0.8]), 1.6e-3 / 7 * np.array([0.0, 0.6, 0.8])])


def test_a_known_hand_eye_drift_is_recovered():
    """Eight frames 1 s apart whose hand-eye drifts linearly (as well as the known hand-eye error and joint offsets):
    the drift term recovers each frame's hand-eye and the drift itself; without it the constant hand-eye cannot
    follow it. Tolerances: the drift over the window within 0.4 degrees and 0.6 mm of its 0.8 degrees and 1.6 mm
    (more than half of it recovered; measured 0.24 degrees, 0.24 mm), each frame's hand-eye rotation within the
    issue's target, 0.3 degrees (measured 0.26 at worst; 0.70 without the drift term)."""
    cam, models, truth, logged, labels, _ = make_frames(8, OFFSETS, HAND_EYE, seed=2, camera_drift=DRIFT_RATE)
    exact = [k.camera.inverse() @ t.camera for k, t in zip(logged, truth, strict=True)]
    errs = {}
    # a prior ten times the error model's (DRIFT), so that the test checks the term, its time and its derivatives
    # rather than the prior's pull (with DRIFT's prior most of this drift, twice the model's, is left: 0.68 of 0.8
    # degrees)
    for tag, drift in (("drift", DriftPrior(4.0, 8.0)), ("constant", None)):
        fit = calibrate_frames(cam, logged, labels, models, CalibrationConfig(rounds=2), drift=drift)
        errs[tag] = np.array([camera_error(fit.calibration.camera_at(k.timestamp_s), e) for k, e in
                              zip(logged, exact, strict=True)])
        if drift is not None:
            d = fit.calibration.drift
            assert d is not None and (d.start, d.end, d.t_ref) == (0.0, 7.0, 3.5), d
            got = np.asarray(d.rate) * 7
            want = DRIFT_RATE * 7
            rot_err = np.rad2deg(np.linalg.norm(got[:3] - want[:3]))
            mm_err = 1000 * np.linalg.norm(got[3:] - want[3:])
            assert rot_err < 0.4 and mm_err < 0.6, (rot_err, mm_err, got, want)
    # each frame's rotation within the target; the translation within 1.5 mm: this seed's hand-eye
    # translation is left at 1.0 mm with no drift in the data either (the camera-arm trade, docs/correction.md)
    assert errs["drift"][:, 0].max() < 1.5 and errs["drift"][:, 1].max() < 0.3, errs["drift"]
    # the constant hand-eye is off at the window's ends by about half the drift (0.4 degrees, 0.8 mm)
    assert errs["constant"][:, 1].max() > 0.3 and errs["constant"][:, 1].max() > 1.5 * errs["drift"][:, 1].max(), errs


def test_the_drift_after_the_constant_terms_holds_the_arms_and_still_recovers_the_drift(monkeypatch):
    """``DriftPrior(stage="after")``: the rounds fit the constant terms with the drift held at 0, then one solve frees
    only the hand-eye and its drift (the arms held). More than half of the drift is recovered: within 0.4 degrees of
    its 0.8 and 0.8 mm of its 1.6 (measured 0.28 degrees, 0.63 mm; the joint fit 0.24 and 0.24)."""
    from tipseg.correction import calibration as calib

    cam, models, _truth, logged, labels, _ = make_frames(8, OFFSETS, HAND_EYE, seed=2, camera_drift=DRIFT_RATE)
    masks = []
    solve = calib._solve
    monkeypatch.setattr(calib, "_solve", lambda window, v, free, *a: masks.append(free.copy()) or solve(window, v, free, *a))
    fit = calibrate_frames(cam, logged, labels, models, CalibrationConfig(rounds=2), drift=DriftPrior(4.0, 8.0, stage="after"))
    n_main = len(masks[0]) - 6
    assert [m[n_main:].any() for m in masks[:3]] == [False, False, True]  # two rounds without the drift, then with it
    assert masks[2][:6].all() and not masks[2][6:n_main].any()  # the last: the hand-eye and its drift only
    got, want = np.asarray(fit.calibration.drift.rate) * 7, DRIFT_RATE * 7
    assert np.rad2deg(np.linalg.norm(got[:3] - want[:3])) < 0.4 and 1000 * np.linalg.norm(got[3:] - want[3:]) < 0.8, got
    from tipseg.errors import TipsegError

    with pytest.raises(TipsegError, match="stage"):
        DriftPrior(stage="later")


def test_a_wrong_rcm_is_flagged():
    """One arm's log comes from an RCM 1 cm off (a port guessed wrong, as an importer would take it): the RCM
    check names the pair of arms whose pivots disagree, by about that much (it flags above 5 mm: right pivots
    disagreed by up to 2.65 mm on the development set)."""
    cam, models, _truth, logged, labels, _ = make_frames(6, rcm_error={"PSM1": [0.0, 0.01, 0.0]}, seed=1)
    fit = calibrate_frames(cam, logged, labels, models, CalibrationConfig(rounds=1))
    flagged = fit.rcm_check["flagged"]
    assert len(flagged) == 1 and flagged[0]["arms"] == ["PSM1", "PSM2"], fit.rcm_check
    assert 7.0 < flagged[0]["disagree_mm"] < 13.0, flagged


def test_the_terms_jacobian_matches_central_differences():
    """The derivative of the per-frame correction with respect to the terms, which chains the per-frame fit's
    Jacobian into the calibration's (right perturbations of the base rotation; tau, wrist and jaw additive)."""
    _, _, _, logged, _, _ = make_frames(2, OFFSETS, HAND_EYE)
    rng = np.random.default_rng(3)
    k = logged[1]
    for name, arm in k.arms.items():
        la = LoggedArm.of(k.camera, arm.parts)
        cal = ArmCalibration(tuple(arm.parts["base"].position + rng.normal(size=3) * 0.05)).with_vector(
            rng.normal(size=12) * 0.02)
        D = cal.terms_jacobian(la)
        R0, *_rest0 = cal.terms(la)
        num = np.zeros_like(D)
        h = 1e-6
        for j in range(12):
            cols = []
            for s in (1, -1):
                v = cal.vector.copy()
                v[j] += s * h
                R, tau, p, y, jaw = cal.with_vector(v).terms(la)
                cols.append(np.concatenate([Rotation.from_matrix(R0.T @ R).as_rotvec(), tau, [p, y, jaw]]))
            num[:, j] = (cols[0] - cols[1]) / (2 * h)
        assert np.abs(D - num).max() < 1e-6, (name, np.abs(D - num).max())


def test_the_calibration_file_round_trips_and_applies(known_case, tmp_path):
    (_cam, _models, _truth, logged, _labels, _), fit = known_case
    assert fit.calibration.drift is None  # a constant hand-eye unless asked for
    drift = CameraDrift((0.002, -0.001, 0.003, 1e-4, -2e-4, 5e-5), t_ref=2.5, start=0.0, end=5.0)
    written = Calibration("proc", fit.calibration.camera, fit.calibration.arms, fit.calibration.camera_sigma,
                          {"note": "x"}, drift)
    back = read_calibration(write_calibration(tmp_path / "c.yaml", written))
    assert back.procedure == "proc" and back.meta == {"note": "x"} and back.digest == written.digest
    bd, wd = back.drift, written.drift
    assert np.allclose([*bd.rate, bd.t_ref, bd.start, bd.end], [*wd.rate, wd.t_ref, wd.start, wd.end], rtol=1e-8, atol=0)
    assert bd.beyond == wd.beyond == "clamp"
    for k in logged[:2]:
        a, b = written.apply(k), back.apply(k)
        assert a.camera.distance_to(b.camera)[0] < 1e-8
        for n in k.arms:
            for p in ("base", "wrist", "tip"):
                assert a.arms[n].parts[p].distance_to(b.arms[n].parts[p])[0] < 1e-8
    # without a drift the file is format 1, as before, and keeps its digest (render cache keys) whatever the drift
    assert yaml.safe_load((tmp_path / "c.yaml").read_text())["tipseg_calibration"] == 2
    const = replace(written, drift=None)
    write_calibration(tmp_path / "c1.yaml", const)
    d = yaml.safe_load((tmp_path / "c1.yaml").read_text())
    assert d["tipseg_calibration"] == 1 and "camera_drift" not in d
    assert read_calibration(tmp_path / "c1.yaml").drift is None and const.digest != written.digest


def test_the_drift_is_held_at_the_window_ends():
    """Beyond the window the drift holds its end value (``beyond="clamp"``) or extrapolates the line."""
    drift = CameraDrift((0.01, -0.02, 0.005, 1e-4, 0.0, -2e-4), t_ref=5.0, start=2.0, end=8.0)
    cal = Calibration("p", Pose([0.001, 0.0, 0.002], Rotation.from_rotvec([0.0, 0.01, 0.0]).as_quat()), drift=drift)
    assert cal.camera_at(5.0).distance_to(cal.camera)[0] < 1e-12
    assert cal.camera_at(20.0).distance_to(cal.camera_at(8.0))[0] < 1e-12
    assert cal.camera_at(-3.0).distance_to(cal.camera_at(2.0))[0] < 1e-12
    ext = replace(cal, drift=replace(drift, beyond="extrapolate"))
    want = cal.camera @ Correction.camera_from_vector(15.0 * np.asarray(drift.rate))
    assert ext.camera_at(20.0).distance_to(want)[0] < 1e-12 and ext.camera_at(8.0).distance_to(cal.camera_at(8.0))[0] < 1e-12


def test_the_drift_jacobians_match_central_differences():
    """The derivative of ``E(t) = E0 Exp(dt r)`` (right perturbation of its rotation, its translation) with
    respect to ``E0``'s vector and the rate, which chains the per-frame fit's camera Jacobian into the drift."""
    rng = np.random.default_rng(5)
    for _ in range(3):
        e0 = np.concatenate([rng.normal(size=3) * 0.05, rng.normal(size=3) * 0.004])  # a few degrees, mm
        rate, dt = rng.normal(size=6) * [0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4], 7.0
        D0, Dr = drift_jacobians(e0, rate, dt)

        def E(e, r, dt=dt):
            return Correction.camera_from_vector(e) @ Correction.camera_from_vector(dt * np.asarray(r))

        base = E(e0, rate)
        h = 1e-6
        for D, which in ((D0, 0), (Dr, 1)):
            num = np.zeros((6, 6))
            for j in range(6):
                cols = []
                for s in (1, -1):
                    x = [e0.copy(), rate.copy()]
                    x[which][j] += s * h
                    p = E(*x)
                    cols.append(np.concatenate([(base.rotation.inv() * p.rotation).as_rotvec(),
                                                np.asarray(p.position) - np.asarray(base.position)]))
                num[:, j] = (cols[0] - cols[1]) / (2 * h)
            assert np.abs(D - num).max() < 1e-7, (which, np.abs(D - num).max())


def test_the_zero_calibration_changes_nothing():
    _, _, _, logged, _, _ = make_frames(1)
    k = logged[0]
    cal = Calibration("p", Pose.identity(), {n: ArmCalibration((0.0, 0.0, 0.0)) for n in k.arms})
    kk = cal.apply(k)
    for n in k.arms:
        for p in ("base", "wrist", "tip"):
            assert kk.arms[n].parts[p].distance_to(k.arms[n].parts[p])[0] < 1e-12


def test_the_closed_loop_keeps_an_online_calibration(known_case):
    """``ClosedLoop(..., calibration_window=3)`` (predict --correct-kinematics --calibrate-window 3): every three
    frames the constant terms are estimated again over the last three, and each later frame's correction
    starts from the calibrated kinematics."""
    from tipseg.correction import ClosedLoop

    (cam, models, truth, logged, labels, instances), _ = known_case
    loop = ClosedLoop(models, RenderConfig(decimation=10, scale=1), calibration_window=3, calibration_every=3)
    starts = []
    for k, lab, inst in zip(logged, labels, instances, strict=True):
        cal = loop.online.calibration
        starts.append(_tip_errors_mm(cal, [k], [truth[len(starts)]]).mean())
        loop.step(cam, k, lab, lab, inst)
    assert [h["frames_seen"] for h in loop.online.history] == [3, 6]
    # frames 0-2 start from the log (4-5 mm off), frames 3-5 from the calibration of frames 0-2
    assert min(starts[:3]) > 3.0 and max(starts[3:]) < 1.5, starts
    mm, deg = camera_error(loop.online.calibration.camera, HAND_EYE.inverse())
    assert mm < 1.5 and deg < 0.5, (mm, deg)
    assert len(loop.history) == 6  # the per-frame hand-eye rows go on across the updates


def test_the_rcm_check_flags_only_disagreements_above_its_threshold():
    """Right pivots disagree by a few mm after a fit (2.65 mm on the development set, with a standard deviation of
    a tenth of that): under ``flag_mm`` (5 mm) a disagreement is not flagged, however small its sigma."""
    from tipseg.correction.calibration import N_ARM, Pivot, _rcm_check

    names = ["a", "b"]
    pivot = Pivot(np.zeros(3), 0.0, 10.0, np.array([0.0, 0.0, 1.0]), 10)
    cov = np.eye(6 + 2 * N_ARM) * (1e-4) ** 2  # 0.1 mm
    for gap_mm, flagged in ((3.0, False), (8.0, True)):
        v = np.zeros(6 + 2 * N_ARM)
        v[6 + 8] = gap_mm * 1e-3  # arm a's pivot shift along x
        out = _rcm_check(names, v, cov, CalibrationConfig(), {"a": pivot, "b": pivot})
        assert bool(out["flagged"]) == flagged, (gap_mm, out)


def _moving_frames(n: int, latency_s: float, width: int = 320, height: int = 240):
    """Frames 0.5 s apart of two instruments moving smoothly (about 5 cm/s at the wrist), and a kinematics log
    that lags the video by ``latency_s``: ``logged_at(dt)`` gives each frame's logged kinematics read at
    ``t + dt`` (the pose of ``t + dt - latency_s``); labels are the exact render at ``t``."""
    cam = default_endoscope_camera(width, height)
    models = {m: builtin_model(m) for _, m, _, _ in SETUP}
    rcms = {name: rcm_towards(p, w) for name, _, p, w in SETUP}
    times = [0.5 * f for f in range(n)]

    def at(t: float) -> FrameKinematics:
        arms = {}
        for i, (name, model, _, w) in enumerate(SETUP):
            ph = 1.7 * i
            target = np.asarray(w) + 0.012 * np.array([np.sin(4 * t + ph), np.cos(3.3 * t + ph), 0.5 * np.sin(2.1 * t)])
            rcm = rcms[name]
            yaw, pitch = shaft_angles(rcm, target)
            q = [yaw, pitch, float(np.linalg.norm(target - rcm.position)) + 0.0156, 1.2 * np.sin(2.5 * t + ph),
                 0.6 * np.sin(3 * t + ph), 0.6 * np.cos(2.7 * t + ph), 0.5 + 0.3 * np.sin(3.5 * t)]
            arms[name] = ArmKinematics(name, model, forward_kinematics(PSMJoints(*q), rcm), q[6], t)
        return FrameKinematics(t, Pose.identity(), arms)

    ren = KinematicsRenderer(RenderConfig(decimation=1, scale=1))
    labels = [ren.render_frame(cam, at(t), models).labels for t in times]

    def logged_at(dt: float) -> list:
        return [replace(at(t + dt - latency_s), timestamp_s=t) for t in times]

    return cam, models, labels, logged_at


def test_a_known_kinematics_latency_is_found():
    """A log 60 ms behind the video: the search finds the lag to one step, and the calibration reads the
    kinematics there; with ``latency_ms`` 0 no search runs (the default searches +-100 ms)."""
    from tipseg.correction.calibration import calibrate_with_latency

    cam, models, labels, logged_at = _moving_frames(6, 0.06)
    cfg = CalibrationConfig(rounds=1, latency_ms=100, latency_step_ms=10, latency_min_frames=6)
    fit = calibrate_with_latency(cam, logged_at, labels, models, cfg)
    assert abs(fit.latency["estimate_ms"] - 60) <= 10, fit.latency
    assert fit.calibration.latency_s == pytest.approx(fit.latency["estimate_ms"] / 1000)
    assert fit.latency["tip_iou_at_estimate"] > fit.latency["tip_iou_at_0"] + 0.05, fit.latency
    assert len(fit.latency["curve"]) == 21
    plain = calibrate_with_latency(cam, logged_at, labels, models, CalibrationConfig(rounds=1, latency_ms=0))
    assert plain.latency is None and plain.calibration.latency_s == 0.0
    assert CalibrationConfig().latency_ms == 100
    few = calibrate_with_latency(cam, logged_at, labels, models, CalibrationConfig(rounds=1))  # 6 < 10 frames
    assert few.latency is None


def test_a_latency_round_trips_and_shifts_the_matched_rows(tiny_dataset, tmp_path):
    """The file keeps the latency (format 3; its digest changes); attached, every verb's frame kinematics are
    the rows read at t + latency (interpolated), the frame keeping its time."""
    from tipseg.correction.calibration_model import attach_calibration
    from tipseg.data import read_dataset

    lat = Calibration("p", latency_s=0.05)
    back = read_calibration(write_calibration(tmp_path / "l.yaml", lat))
    d = yaml.safe_load((tmp_path / "l.yaml").read_text())
    assert d["tipseg_calibration"] == 3 and d["kinematics_latency_ms"] == 50.0
    assert back.latency_s == pytest.approx(0.05) and back.digest == lat.digest != Calibration("p").digest
    ds = read_dataset(tiny_dataset)
    name = next(iter(ds.procedures))
    proc = ds.procedures[name]
    t = proc.record(1).timestamp_s
    logged_now = proc.frame_kinematics(t, logged=True)
    attach_calibration(ds, Calibration(name, latency_s=0.05))
    k = proc.frame_kinematics(t)
    assert k.timestamp_s == t
    want = proc.kinematics.match(t + 0.05, mode="interpolate", logged=True)
    arm = next(iter(k.arms))
    assert k.arms[arm].parts["tip"].distance_to(want.arms[arm].parts["tip"])[0] < 1e-9
    assert k.arms[arm].parts["tip"].distance_to(logged_now.arms[arm].parts["tip"])[0] > 1e-6
