"""Smooth, plausible robot motion: a wandering endoscope and RCM-constrained instrument arms.

World frame: metres, z up out of the tissue (see :mod:`tipseg.synth.tissue`). Every quantity is a
smooth function of time (sums of random sinusoids, :class:`~tipseg.synth.noise.SmoothSignal`), so
frames (0.5 fps) and kinematics rows (5 Hz, jittered) sample one and the same continuous motion.

* The endoscope looks at a slowly wandering work point from its working distance and tilt; in a
  close-focus event it dives to about half that distance for a second or two, stopping short of the
  nearest wrist or jaw.
* Each arm's instrument enters through a remote centre of motion (RCM, the port) outside the view, on
  the endoscope's side of the field (:func:`instrument_port`), so its shaft runs in from an image corner.
  Its outer yaw/pitch aim the shaft at a target near the work point (solved in closed form for the
  dVRK chain's shaft direction), insertion brings the jaws there, and a clamp against the tissue
  height keeps the jaws on or above the surface, except in occlusion events, where they are pushed
  a few millimetres into it (the tissue then hides part of the tip). Roll, wrist and jaw move too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tipseg.geometry import Pose, look_at
from tipseg.instruments import JAW_RANGE, PSMJoints, forward_kinematics
from tipseg.synth.noise import SmoothSignal
from tipseg.synth.profiles import SceneProfile
from tipseg.synth.tissue import Tissue

#: Arm names in kinematics.csv, in arm-index order.
ARM_NAMES = ("psm1", "psm2", "psm3")
#: The insertion joint places the wrist-pitch axis this far short of `insertion` beyond the RCM.
_INSERTION_OFFSET = 0.0156
#: Jaw end in the tip frame (the jaws run along tip z; 10-13 mm long).
_JAW_END = np.array([[0.0, 0.0, 0.011], [0.0, 0.0, 0.0]])
#: How far in front of the lens (m, along the view) the nearest wrist or jaw stays in a close-focus dive.
LENS_CLEARANCE_M = 0.015
#: How long an event (occlusion, close focus) takes to build up and fade, and how long it holds (s).
EVENT_RAMP_S, EVENT_HOLD_S = 0.6, 0.6


def event_weight(t, centres: np.ndarray) -> np.ndarray:
    """1 within ``EVENT_HOLD_S`` of an event centre, smoothly down to 0 over ``EVENT_RAMP_S``."""
    t = np.asarray(t, dtype=np.float64)
    if len(centres) == 0:
        return np.zeros_like(t)
    d = np.min(np.abs(t[..., None] - np.asarray(centres)), axis=-1)
    x = np.clip(1.0 - (d - EVENT_HOLD_S) / EVENT_RAMP_S, 0.0, 1.0)
    return x * x * (3 - 2 * x)  # smoothstep


def shaft_angles(rcm: Pose, target) -> tuple[float, float]:
    """Outer (yaw, pitch) that point the shaft from ``rcm`` at ``target``.

    The dVRK chain's shaft direction in the RCM frame is ``(sin p, -sin y cos p, cos y cos p)``
    (see :mod:`tipseg.instruments.kinematics`), inverted here in closed form.
    """
    u = rcm.rotation.inv().apply(np.asarray(target, dtype=np.float64) - rcm.position)
    u /= np.linalg.norm(u)
    return float(np.arctan2(-u[1], u[2])), float(np.arcsin(np.clip(u[0], -1, 1)))


@dataclass(frozen=True)
class ArmPlan:
    """One arm: its instrument, RCM, and the smooth signals of its motion."""

    name: str
    instrument_type: str
    rcm: Pose
    offset: np.ndarray  # (2,) target offset from the work point (m)
    aim: tuple[SmoothSignal, SmoothSignal]  # x, y wander of the target (m)
    hover: SmoothSignal  # unit-std signal -> height of the jaws above the tissue
    roll: SmoothSignal
    wrist_pitch: SmoothSignal
    wrist_yaw: SmoothSignal
    jaw: SmoothSignal
    occlusion_events: np.ndarray  # centres (s) of the times the jaws are pushed into the tissue
    press_depth: float  # how far (m) into the tissue, in those events


@dataclass(frozen=True)
class CameraPlan:
    centre: np.ndarray  # (2,) nominal work point
    wander: tuple[SmoothSignal, SmoothSignal]  # slow x, y wander of the work point (m)
    distance: SmoothSignal  # working distance (m)
    tilt: float  # radians from straight down
    azimuth: float  # horizontal direction from the work point to the endoscope port
    close_events: np.ndarray  # centres (s) of close-focus dives
    close_factor: float  # distance multiplier at the bottom of a dive


@dataclass(frozen=True)
class MotionPlan:
    """The whole procedure's motion; evaluate it at any time ``t`` (s)."""

    camera: CameraPlan
    arms: tuple[ArmPlan, ...]
    tissue: Tissue

    # -- endoscope -----------------------------------------------------------------------------------
    def work_point(self, t: float) -> np.ndarray:
        c = self.camera
        xy = c.centre + np.array([c.wander[0](t), c.wander[1](t)])
        return np.array([xy[0], xy[1], float(self.tissue.height_at(xy)[0])])

    def camera_distance(self, t: float) -> float:
        """The lens's distance from the work point: the working distance, less in a close-focus dive, which
        stops :data:`LENS_CLEARANCE_M` short of the nearest wrist or jaw (the instruments come from the
        endoscope's side; a dive must not pass them)."""
        c = self.camera
        w = float(event_weight(t, c.close_events))
        d = float(c.distance(t)) * (1.0 - w * (1.0 - c.close_factor))
        if w <= 0.0:
            return d
        target = self.work_point(t)
        view_from = camera_axes(c)[2]
        nearest = max(float((p - target) @ view_from) for k in range(len(self.arms))
                      for p in self._wrist_and_jaws(k, t))
        return max(d, nearest + LENS_CLEARANCE_M)

    def _wrist_and_jaws(self, arm: int, t: float) -> np.ndarray:
        poses, _ = self.part_poses(arm, t)
        return np.vstack([poses["wrist"].position[None], poses["tip"].transform_points(_JAW_END)])

    def camera_pose(self, t: float) -> Pose:
        c = self.camera
        target = self.work_point(t)
        horiz = np.array([np.cos(c.azimuth), np.sin(c.azimuth), 0.0])
        view_from = np.sin(c.tilt) * horiz + np.array([0.0, 0.0, np.cos(c.tilt)])
        eye = target + self.camera_distance(t) * view_from
        return look_at(eye, target, up=-horiz)  # image top = away from the endoscope port

    def close_focus(self, t: float) -> float:
        """Weight (0..1) of a close-focus dive at ``t``."""
        return float(event_weight(t, self.camera.close_events))

    # -- arms ----------------------------------------------------------------------------------------
    def joints(self, arm: int, t: float) -> PSMJoints:
        a = self.arms[arm]
        work = self.work_point(t)
        xy = work[:2] + a.offset + np.array([a.aim[0](t), a.aim[1](t)])
        ground = float(self.tissue.height_at(xy)[0])
        # softplus: 1 mm .. ~1.5 cm above, and never more than a fifth of the way to the lens (the instruments
        # come from the endoscope's side: a hovering wrist would fill the image)
        hover = min(0.001 + 0.005 * np.log1p(np.exp(float(a.hover(t)))), 0.2 * float(self.camera.distance(t)))
        target = np.array([xy[0], xy[1], ground + hover])
        yaw, pitch = shaft_angles(a.rcm, target)
        insertion = float(np.linalg.norm(target - a.rcm.position)) + _INSERTION_OFFSET - 0.012
        q = PSMJoints(yaw, pitch, insertion, float(a.roll(t)), float(np.clip(a.wrist_pitch(t), -1.2, 1.2)),
                      float(np.clip(a.wrist_yaw(t), -1.2, 1.2)),
                      float(np.clip(0.35 + 0.45 * a.jaw(t), JAW_RANGE[0] * 0.25, np.deg2rad(70))))
        press = float(event_weight(t, a.occlusion_events)) * a.press_depth
        return self._clamp(q, a.rcm, clearance=0.0005 - press)

    def _clamp(self, q: PSMJoints, rcm: Pose, clearance: float) -> PSMJoints:
        """Pull the instrument back along its shaft until wrist and jaws clear the tissue by ``clearance``."""
        for _ in range(4):
            poses = forward_kinematics(q, rcm)
            pts = np.vstack([poses["tip"].transform_points(_JAW_END), poses["wrist"].position[None]])
            deficit = float(np.max(self.tissue.height_at(pts[:, :2]) + clearance - pts[:, 2]))
            if deficit <= 1e-5:
                break
            down = -float(poses["base"].rotation.apply([0.0, 0.0, 1.0])[2])  # shaft's downward slope
            q = PSMJoints(q.yaw, q.pitch, q.insertion - deficit / max(down, 0.3), q.roll, q.wrist_pitch,
                          q.wrist_yaw, q.jaw)
        return q

    def part_poses(self, arm: int, t: float) -> tuple[dict[str, Pose], float]:
        q = self.joints(arm, t)
        return forward_kinematics(q, self.arms[arm].rcm), q.jaw


def _choose(rng: np.random.Generator, mix: dict[str, float]) -> str:
    names = sorted(mix)
    w = np.array([mix[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def event_times(rng: np.random.Generator, rate: float, slots: int, period: float, t0: float) -> np.ndarray:
    """Centres of events that hit each frame slot with probability ``rate`` (slot k at t0 + k period)."""
    hit = rng.random(slots) < rate
    return t0 + period * np.flatnonzero(hit).astype(np.float64)


#: Instrument ports seen from the work point: angle from the endoscope's axis, to the left and right of the
#: image (degrees), how far towards the image bottom (degrees), and their distance from the work point (m).
PORT_SPREAD_DEG, PORT_DROP_DEG, PORT_DISTANCE_M = (28.0, 50.0), (10.0, 30.0), (0.11, 0.17)
#: Lowest elevation of a port above the work point (sine of the angle): ports are in the abdominal wall.
_MIN_PORT_RISE = 0.30


def camera_axes(camera: CameraPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nominal endoscope's image right, image down and backward (work point -> lens) axes in the world."""
    horiz = np.array([np.cos(camera.azimuth), np.sin(camera.azimuth), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    back = np.sin(camera.tilt) * horiz + np.cos(camera.tilt) * up
    down = np.cos(camera.tilt) * horiz - np.sin(camera.tilt) * up  # image top = away from the endoscope port
    right = np.cross(down, -back)
    return right, down, back


def instrument_port(camera: CameraPlan, arm: int, rng: np.random.Generator, scope_angle_deg: float = 0.0) -> np.ndarray:
    """Where arm ``arm``'s remote centre of motion sits: on the endoscope's side of the field, as the ports
    of a robotic procedure are (a triangle of ports in the abdominal wall, 8-10 cm apart, 10-20 cm from the
    target). Arms 0 and 1 enter from the lower right and lower left of the image at 22-42 degrees to the
    endoscope's axis, so their shafts run from an image corner towards the centre, growing as they come
    nearer the lens (the reference frame's shaft takes 14 % of the image); a third arm comes from the top.
    """
    right, down, back = camera_axes(camera)
    if scope_angle_deg:  # an angled scope looks down past its shaft: the ports sit around the shaft's axis
        a = np.deg2rad(scope_angle_deg)
        back, down = np.cos(a) * back - np.sin(a) * down, np.cos(a) * down + np.sin(a) * back
    spread = np.deg2rad(rng.uniform(*PORT_SPREAD_DEG))
    drop = np.deg2rad(rng.uniform(*PORT_DROP_DEG))
    side = (1.0, -1.0, rng.choice([-1.0, 1.0]) * 0.3)[arm]
    if arm == 2:  # across the field: from the image top, spread less to the side
        drop = -np.deg2rad(rng.uniform(30.0, 45.0))
    d = np.cos(spread) * back + side * np.sin(spread) * right + np.sin(drop) * down
    d /= np.linalg.norm(d)
    if d[2] < _MIN_PORT_RISE:  # keep the port up in the abdominal wall: lift it towards the lens axis
        for w in np.linspace(0.0, 1.0, 21):
            e = (1 - w) * d + w * back
            e /= np.linalg.norm(e)
            if e[2] >= _MIN_PORT_RISE:
                d = e
                break
    return np.array([*camera.centre, 0.0]) + rng.uniform(*PORT_DISTANCE_M) * d


def plan_motion(scene: SceneProfile, artefact_rates, tissue: Tissue, rng: np.random.Generator, slots: int,
                frame_period: float, t0: float) -> MotionPlan:
    """Draw one procedure's set-up (ports, instruments, working distance) and motion signals.

    Event times come from their own stream, so the set-up does not depend on ``slots``.
    """
    events = np.random.default_rng(rng.integers(0, 2**63 - 1))
    tilt = np.deg2rad(rng.uniform(scene.camera_tilt_deg.low, scene.camera_tilt_deg.high))
    azimuth = -np.pi / 2 + rng.normal(0.0, 0.15)
    d_lo, d_hi = scene.working_distance_mm.low * 1e-3, scene.working_distance_mm.high * 1e-3
    camera = CameraPlan(
        centre=rng.uniform(-0.01, 0.01, 2),
        wander=(SmoothSignal.random(rng, 0.008, 0.004, 0.03), SmoothSignal.random(rng, 0.008, 0.004, 0.03)),
        distance=SmoothSignal.random(rng, (d_hi - d_lo) / 4, 0.004, 0.03, offset=(d_lo + d_hi) / 2),
        tilt=float(tilt), azimuth=float(azimuth),
        close_events=event_times(events, artefact_rates.close_focus, slots, frame_period, t0),
        close_factor=float(rng.uniform(0.4, 0.55)),
    )
    n_arms = 3 if rng.random() < scene.third_arm_probability else 2
    back = camera_axes(camera)[2]
    arms = []
    for i in range(n_arms):
        port = instrument_port(camera, i, rng, scene.scope_angle_deg)
        across = port - np.array([*camera.centre, 0.0])
        across -= float(across @ back) * back  # the port's direction across the image
        toward = across[:2] / max(float(np.linalg.norm(across[:2])), 1e-9)
        offset = 0.006 * toward  # each instrument works on its own side of the work point
        rcm = look_at(port, np.array([*(camera.centre + offset), 0.0]), up=(0.0, 0.0, 1.0))
        arms.append(ArmPlan(
            name=ARM_NAMES[i], instrument_type=_choose(rng, scene.instrument_mix), rcm=rcm, offset=offset,
            aim=(SmoothSignal.random(rng, 0.007, 0.02, 0.2), SmoothSignal.random(rng, 0.007, 0.02, 0.2)),
            hover=SmoothSignal.random(rng, 1.0, 0.03, 0.3, offset=-0.3),
            roll=SmoothSignal.random(rng, 0.9, 0.01, 0.15, offset=rng.uniform(-1.5, 1.5)),
            wrist_pitch=SmoothSignal.random(rng, 0.45, 0.03, 0.3), wrist_yaw=SmoothSignal.random(rng, 0.45, 0.03, 0.3),
            jaw=SmoothSignal.random(rng, 1.0, 0.05, 0.5),
            occlusion_events=event_times(events, artefact_rates.occlusion, slots, frame_period, t0),
            press_depth=float(rng.uniform(0.003, 0.007)),
        ))
    return MotionPlan(camera=camera, arms=tuple(arms), tissue=tissue)
