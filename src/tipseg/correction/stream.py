"""Correcting a stream: warm starts and a temporal filter for the slowly varying hand-eye part.

Per frame, the fit starts from the previous frame's correction, and its camera prior is centred on the
filtered hand-eye estimate ``E``; after the fit, ``E <- E + a (E_frame - E)`` on (rotation vector,
translation) with ``a = camera_filter``. The hand-eye error changes over minutes, so ``E`` averages the
per-frame camera estimates (in which per-arm errors and segmentation noise also show) and is what a robot
team feeds back to its calibration; each frame's corrected kinematics are that frame's own fit (camera
and arm terms fitted together), pulled towards ``E`` by the prior.
"""

from __future__ import annotations

import numpy as np

from tipseg.config import CorrectionConfig
from tipseg.correction.fit import CorrectionFitter, FitResult
from tipseg.correction.parameters import Correction
from tipseg.geometry import PinholeCamera, Pose


class StreamCorrector:
    """``corrector.correct(camera, kinematics, segmentation)`` frame after frame; ``hand_eye`` is the filtered
    camera correction so far, ``history`` one row per frame (time, hand-eye and per-frame camera vectors)."""

    def __init__(self, instruments: dict, config: CorrectionConfig | None = None, fitter: CorrectionFitter | None = None):
        self.config = config or CorrectionConfig()
        self.fitter = fitter or CorrectionFitter(self.config)
        self.instruments = instruments
        self.hand_eye = Pose.identity()
        self._last: Correction | None = None
        self._frames = 0
        self.history: list[dict] = []

    def correct(self, camera: PinholeCamera, kinematics, segmentation: np.ndarray) -> FitResult:
        init = Correction(self.hand_eye, dict(self._last.arms)) if self._last is not None else None
        res = self.fitter.fit(camera, kinematics, self.instruments, segmentation, init=init,
                              camera_prior=self.hand_eye if self._frames else None)
        a = self.config.camera_filter if self._frames else 1.0
        he = Correction.camera_vector(self.hand_eye)
        he = he + a * (Correction.camera_vector(res.correction.camera) - he)
        self.hand_eye = Correction.camera_from_vector(he)
        self._last = res.correction
        self._frames += 1
        self.history.append({"timestamp_s": float(kinematics.timestamp_s), "hand_eye": he.tolist(),
                             "frame_camera": Correction.camera_vector(res.correction.camera).tolist()})
        # downstream uses this frame's own fit: its per-arm terms were fitted together with its camera, whose
        # prior the filtered hand-eye centres (swapping in the filtered camera would undo the arm terms' fit)
        return res
