"""Online kinematics correction from the segmentation (beyond the paper; docs/correction.md).

After the network has segmented a frame, fit a small correction of the kinematics (the camera pose and,
per arm, a base rotation and translation and the two wrist angles, along the instrument's chain) that
makes the render match the segmentation; re-render with it and use the corrected R and poses downstream.
"""

from tipseg.correction.closed_loop import ClosedLoop, CorrectedRenders, LoopStep, summarise_steps
from tipseg.correction.fit import CorrectionFitter, FitResult
from tipseg.correction.metrics import tip_iou, tip_offsets
from tipseg.correction.parameters import ArmCorrection, Correction, corrected_parts
from tipseg.correction.stream import StreamCorrector

__all__ = ["ArmCorrection", "ClosedLoop", "CorrectedRenders", "Correction", "CorrectionFitter", "FitResult", "LoopStep",
           "StreamCorrector", "corrected_parts", "summarise_steps", "tip_iou", "tip_offsets"]
