"""Fit a frame into the network's input without distorting it, and map predictions back.

The frame (h, w) is resized by ``s = min(H / h, W / w)`` to ``(round(h s), round(w s))`` and placed in
the top-left corner of the (H, W) input; the rest is padding (image 0, labels 0 = background). A
prediction is cropped to that region and resized to the label's size before it is scored, so no
metric is ever computed on a resized label.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F


class Letterbox(NamedTuple):
    src_hw: tuple[int, int]  #: the frame's (height, width)
    dst_hw: tuple[int, int]  #: the network input's (height, width)
    inner_hw: tuple[int, int]  #: the resized frame's (height, width) inside the input

    @classmethod
    def fit(cls, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> Letterbox:
        s = min(dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1])
        inner = (min(dst_hw[0], max(1, round(src_hw[0] * s))), min(dst_hw[1], max(1, round(src_hw[1] * s))))
        return cls(tuple(src_hw), tuple(dst_hw), inner)

    def image(self, rgb: np.ndarray) -> np.ndarray:
        """(h, w, 3) uint8 -> (H, W, 3) uint8, area-resized, zero-padded."""
        out = np.zeros((*self.dst_hw, rgb.shape[2]), rgb.dtype)
        ih, iw = self.inner_hw
        out[:ih, :iw] = cv2.resize(rgb, (iw, ih), interpolation=cv2.INTER_AREA)
        return out

    def labels(self, labels: np.ndarray) -> np.ndarray:
        """(h, w) integer labels -> (H, W), nearest-neighbour, padding 0."""
        out = np.zeros(self.dst_hw, labels.dtype)
        ih, iw = self.inner_hw
        out[:ih, :iw] = cv2.resize(labels, (iw, ih), interpolation=cv2.INTER_NEAREST)
        return out

    def logits_back(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) network logits -> (B, C, h, w) at the frame's size (crop the padding, bilinear)."""
        ih, iw = self.inner_hw
        return F.interpolate(logits[..., :ih, :iw].float(), size=self.src_hw, mode="bilinear", align_corners=False)
