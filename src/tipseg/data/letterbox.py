"""Fit a frame into the network's input without distorting it, and map predictions back.

The frame (h, w) is resized by ``s = min(H / h, W / w)`` to ``(round(h s), round(w s))`` and placed in
the top-left corner of the (H, W) input; the rest is padding (image 0, labels 0 = background). A
prediction is cropped to that region and resized to the label's size before it is scored, so no
metric is ever computed on a resized label.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from tipseg.geometry import nearest_index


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

    def sampled_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the frame that :meth:`labels` reads into the inner region (nearest-neighbour)."""
        return nearest_index(self.src_hw[0], self.inner_hw[0]), nearest_index(self.src_hw[1], self.inner_hw[1])

    def pad_labels(self, inner: np.ndarray) -> np.ndarray:
        """Labels already at the inner size (e.g. R rendered at :meth:`sampled_pixels`) -> (H, W), padding 0."""
        out = np.zeros(self.dst_hw, inner.dtype)
        out[: self.inner_hw[0], : self.inner_hw[1]] = inner
        return out

    def logits_back(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) network logits -> (B, C, h, w) at the frame's size (crop the padding, bilinear)."""
        ih, iw = self.inner_hw
        return F.interpolate(logits[..., :ih, :iw].float(), size=self.src_hw, mode="bilinear", align_corners=False)

    def labels_back(self, logits: torch.Tensor) -> np.ndarray:
        """(1, C, H, W) or (C, H, W) logits -> (h, w) uint8 ``argmax_c logits_back(logits)[c]``, exactly, but
        computed only where it can differ from the argmax at the network's resolution.

        Bilinear interpolation blends the 2x2 network pixels around an output pixel, and a convex blend of
        logit vectors that share their argmax keeps it. So an output pixel whose nearest network pixel has
        the same argmax as all of its 3x3 neighbours takes that label; only pixels near a label boundary
        are interpolated (half-pixel bilinear, as ``F.interpolate(..., align_corners=False)``). At 1280x960
        this is ~100x faster than resizing (C, 960, 1280) logits and a channel ``argmax`` on this CPU
        (docs/performance.md). Why by hand: neither OpenCV nor torch resizes only part of a map.
        """
        ih, iw = self.inner_hw
        h, w = self.src_hw
        maps = logits.detach().reshape(-1, *logits.shape[-2:])[:, :ih, :iw].float().cpu().numpy()
        small = maps.argmax(0).astype(np.uint8)
        labels = cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)
        ei, ej = np.nonzero(cv2.dilate(small, _K3) != cv2.erode(small, _K3))  # network pixels near a boundary
        if len(ei) > 0.25 * ih * iw or ih > h or iw > w:
            # boundaries everywhere (e.g. an untrained network), or a reduction (whose bilinear taps can lie
            # beyond the 3x3 neighbours): resize the whole maps
            return _argmax_resized(maps, (h, w))
        if len(ei):
            y0, y1, wy, ry = _taps(ih, h)
            x0, x1, wx, rx = _taps(iw, w)
            ys, xs = _blocks(ry[0][ei], ry[1][ei], rx[0][ej], rx[1][ej])  # their output pixels
            flat = maps.reshape(len(maps), -1)
            r0, r1, c0, c1 = y0[ys] * iw, y1[ys] * iw, x0[xs], x1[xs]
            WY, WX = wy[ys], wx[xs]
            top = np.take(flat, r0 + c0, axis=1) * (1 - WX) + np.take(flat, r0 + c1, axis=1) * WX
            bottom = np.take(flat, r1 + c0, axis=1) * (1 - WX) + np.take(flat, r1 + c1, axis=1) * WX
            labels[ys, xs] = (top * (1 - WY) + bottom * WY).argmax(0)
        return labels


_K3 = np.ones((3, 3), np.uint8)


def _argmax_resized(maps: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """argmax over the channels of ``maps`` (C, h, w) resized (half-pixel bilinear, OpenCV) to ``hw``."""
    size = (hw[1], hw[0])
    best = cv2.resize(maps[0], size, interpolation=cv2.INTER_LINEAR)
    labels = np.zeros(hw, np.uint8)
    for c in range(1, len(maps)):
        m = cv2.resize(maps[c], size, interpolation=cv2.INTER_LINEAR)
        higher = m > best
        np.copyto(best, m, where=higher)
        labels[higher] = c
    return labels


@functools.lru_cache(maxsize=16)
def _taps(n_src: int, n_dst: int):
    """Per output index: the two bilinear source indices and the second's weight (half-pixel convention);
    per source index: the [start, end) of the output indices that take it as nearest (OpenCV's
    ``INTER_NEAREST``, which made the label map)."""
    x = np.maximum((np.arange(n_dst) + 0.5) * (n_src / n_dst) - 0.5, 0.0)
    x0 = np.minimum(np.floor(x).astype(np.intp), n_src - 1)
    nearest = nearest_index(n_src, n_dst)
    src = np.arange(n_src)
    ranges = (np.searchsorted(nearest, src, "left"), np.searchsorted(nearest, src, "right"))
    return x0, np.minimum(x0 + 1, n_src - 1), (x - x0).astype(np.float32), ranges


def _blocks(y_start, y_end, x_start, x_end) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of every pixel of the rectangles [y_start, y_end) x [x_start, x_end)."""
    ny, nx = y_end - y_start, x_end - x_start
    sizes = ny * nx
    block = np.repeat(np.arange(len(sizes)), sizes)
    k = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    return y_start[block] + k // nx[block], x_start[block] + k % nx[block]
