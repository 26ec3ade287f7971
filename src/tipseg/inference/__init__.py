"""Live use of a trained network: the :class:`Segmenter` API and ``tipseg predict`` (issue 8)."""

from tipseg.inference.segmenter import Prediction, Segmenter

__all__ = ["Prediction", "Segmenter"]
