"""Kinematics-error augmentation: R re-rendered in training from the logged kinematics, perturbed (``kin_augment``).

A network trained only on the logged R learns how far that log is off in the training procedures, and
trusts R as much in a procedure whose kinematics are worse. Here each training item's R is re-rendered,
with probability :data:`PROBABILITY`, from its frame's kinematics moved by a random error of the synthetic
error model (:class:`tipseg.config.DeviationConfig`: docs/kinematics-errors.md, with its sources) at a scale
``s ~ U(0, kin_augment)``, so the network sees R from exact to three times as wrong and must learn when to
trust it. The error is a :class:`tipseg.correction.parameters.Correction` (the correction's own
parameterisation: a valid chain whatever the draw)::

    camera  E: a rotation of s U(hand-eye degrees) about a random axis, a translation of s U(hand-eye mm),
               its axial share along the optical axis (calibration pins that down worst)
    each arm:  omega ~ s N(0, [outer, outer, roll] degrees) in the base frame (z = the roll),
               tau = s N(0, insertion mm) along the shaft, wrist pitch and yaw ~ s N(0, wrist degrees),
               jaw ~ s N(0, jaw degrees)

Latency, jitter and cable stretch are not drawn: they need the joint trajectory, and the logged R already
carries the training procedures' own. The draw comes from the item's seed (resumed runs draw the same).

With ``kin_corrected`` = q (``+kincorr``), a share q of the items instead gets :class:`LabelCorrected`'s R: the
frame's logged kinematics corrected against its own label by the per-frame fit of :mod:`tipseg.correction` (the
closed loop's correction, here with the label where the loop has the network's segmentation), so that the network
also sees an R as good as the closed loop's second pass gives it; the other items draw as above.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.config import DeviationConfig
from tipseg.correction.parameters import ArmCorrection, Correction
from tipseg.geometry import Pose

#: Share of training items whose R is re-rendered (the rest keep the logged R, as at test time).
PROBABILITY = 0.8


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / max(float(np.linalg.norm(v)), 1e-12)


def random_error(kinematics, scale: float, rng: np.random.Generator, model: DeviationConfig | None = None) -> Correction:
    """A random kinematics error of ``scale`` times the error model ``model`` for the arms of ``kinematics``."""
    m = model or DeviationConfig()
    deg = np.deg2rad
    angle = scale * deg(rng.uniform(*m.hand_eye_rotation_deg))
    size = scale * 1e-3 * rng.uniform(*m.hand_eye_translation_mm)
    axial = m.hand_eye_axial_share
    lateral = _unit(rng) * np.array([1.0, 1.0, 0.0])
    lateral /= max(float(np.linalg.norm(lateral)), 1e-12)
    t = size * (axial * rng.choice([-1.0, 1.0]) * np.array([0.0, 0.0, 1.0]) + np.sqrt(1 - axial**2) * lateral)
    camera = Pose(t, Rotation.from_rotvec(angle * _unit(rng)).as_quat())
    arms = {}
    for name in kinematics.arms:
        shaft = kinematics.in_camera(name, "base").rotation.apply([0.0, 0.0, 1.0])  # the shaft in the camera frame
        omega = scale * deg(rng.normal(0.0, [m.outer_error_deg, m.outer_error_deg, m.roll_error_deg]))
        tau = scale * 1e-3 * rng.normal(0.0, m.insertion_error_mm) * shaft
        pitch, yaw = scale * deg(rng.normal(0.0, m.wrist_error_deg, 2))
        jaw = scale * deg(rng.normal(0.0, m.jaw_error_deg))
        arms[name] = ArmCorrection(tuple(omega), tuple(tau), float(pitch), float(yaw), float(jaw))
    return Correction(camera, arms)


class LabelCorrected:
    """``corrected(procedure, index) -> R``: the frame's R rendered from its logged kinematics corrected against its
    own label by :class:`tipseg.correction.fit.CorrectionFitter` (default CorrectionConfig), fitted once per frame
    and kept in memory (a fold's training frames: a few MB)."""

    def __init__(self, renders, config=None):
        from tipseg.config import CorrectionConfig
        from tipseg.correction.fit import CorrectionFitter

        self.renders = renders
        self.fitter = CorrectionFitter(config or CorrectionConfig())
        self._cache: dict[tuple[str, int], np.ndarray] = {}
        self._instruments: dict | None = None

    def __call__(self, procedure: str, index: int) -> np.ndarray | None:
        """The corrected R, or None for a frame without a label (it keeps its logged R)."""
        key = (procedure, index)
        if key not in self._cache:
            from tipseg.instruments import load_instrument

            ds = self.renders.dataset
            proc = ds.procedures[procedure]
            frame = proc.load_frame(index, self.renders.tolerance_s, load_left=False, load_right=False)
            if frame.labels is None:
                return None
            if self._instruments is None:
                self._instruments = {t: load_instrument(s, ds.root) for t, s in ds.instruments.items()}
            fit = self.fitter.fit(proc.camera_left, frame.kinematics, self._instruments, frame.labels)
            self._cache[key] = self.renders.render_changed(procedure, index, fit.correction.apply)
        return self._cache[key]


class KinematicsErrorAugment:
    """``aug(procedure, index, rng) -> R or None``: the frame's R re-rendered from perturbed kinematics (for
    :class:`tipseg.data.torch_dataset.FrameSet`'s ``rerender``), or None (keep the logged R). With ``corrected`` (a
    :class:`LabelCorrected`), a share ``corrected_share`` of the items gets its R instead."""

    def __init__(self, renders, max_scale: float, probability: float = PROBABILITY,
                 model: DeviationConfig | None = None, corrected: LabelCorrected | None = None,
                 corrected_share: float = 0.0):
        self.renders, self.max_scale, self.probability = renders, float(max_scale), float(probability)
        self.model = model or DeviationConfig()
        self.corrected, self.corrected_share = corrected, float(corrected_share)

    def __call__(self, procedure: str, index: int, rng: np.random.Generator) -> np.ndarray | None:
        if self.corrected is not None and rng.random() < self.corrected_share:
            return self.corrected(procedure, index)
        if self.max_scale <= 0 or rng.random() >= self.probability:
            return None
        scale = rng.uniform(0.0, self.max_scale)
        return self.renders.render_changed(
            procedure, index, lambda kin: random_error(kin, scale, rng, self.model).apply(kin))
