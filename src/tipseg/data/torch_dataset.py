"""The torch ``Dataset`` of frames: letterboxed image, label and kinematics render R per frame.

Each item is a dict::

    image   (3, H, W) float32, ImageNet-normalised RGB
    render  (H, W) int64 part labels 0..3 rendered from the kinematics (RenderCache)
    target  (H, W) int64 part labels 0..3 from the LabelMe file (absent with ``labels=False``)
    index   int, the position in ``frames``

Frames are read once and kept as uint8 (a 640x480 frame at 256x192 is 150 kB with its masks), so an
epoch costs no disk reads; with ``augment`` the geometric and colour transforms run per item.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from tipseg.data.augment import JointAugment
from tipseg.data.format import Dataset
from tipseg.data.letterbox import Letterbox
from tipseg.data.render_cache import RenderCache
from tipseg.data.splits import FrameRef
from tipseg.matching import DEFAULT_TOLERANCE_S

IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)


def normalise(image_u8: torch.Tensor) -> torch.Tensor:
    """(…, 3, H, W) uint8 -> float32, ImageNet mean/std."""
    return (image_u8.float() / 255.0 - IMAGENET_MEAN) / IMAGENET_STD


class FrameSet(TorchDataset):
    def __init__(self, dataset: Dataset, frames: list[FrameRef], input_hw: tuple[int, int],
                 renders: RenderCache | None, augment: JointAugment | None = None, labels: bool = True,
                 tolerance_s: float | None = None, rerender=None):
        """``rerender(procedure, index, rng) -> R or None``: with a seeded item (training), R drawn afresh at
        the frame's own size (kinematics-error augmentation), None keeping the cached R."""
        self.dataset = dataset
        self.rerender = rerender
        self.frames = list(frames)
        self.input_hw = tuple(input_hw)
        self.renders = renders
        self.augment = augment
        self.labels = labels
        self.tolerance_s = tolerance_s if tolerance_s is not None else (renders.tolerance_s if renders else DEFAULT_TOLERANCE_S)
        self._memo: dict[int, tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]] = {}

    def __len__(self) -> int:
        return len(self.frames)

    def letterbox(self, i: int) -> Letterbox:
        cam = self.dataset.procedures[self.frames[i][0]].camera_left
        return Letterbox.fit((cam.height, cam.width), self.input_hw)

    def raw(self, i: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """The frame at its own size: RGB uint8, labels (or None), R."""
        proc_name, idx = self.frames[i]
        proc = self.dataset.procedures[proc_name]
        frame = proc.load_frame(idx, self.tolerance_s, load_right=False, load_labels=self.labels)
        cam = proc.camera_left
        render = self.renders.labels(proc_name, idx) if self.renders is not None else np.zeros((cam.height, cam.width), np.uint8)
        labels = frame.labels if self.labels else None
        if self.labels and labels is None:
            from tipseg.errors import TipsegError

            raise TipsegError(f"frame {frame.frame_id} has no label file", proc.folder / "frames.csv")
        return frame.left, labels, render

    def _load(self, i: int):
        if i not in self._memo:
            rgb, labels, render = self.raw(i)
            lb = self.letterbox(i)
            image = torch.from_numpy(lb.image(rgb)).permute(2, 0, 1).contiguous()
            target = torch.from_numpy(lb.labels(labels).astype(np.int64)) if labels is not None else None
            self._memo[i] = (image, target, torch.from_numpy(lb.labels(render).astype(np.int64)))
        elif self._memo[i][2] is None:  # an image kept by with_renders: only R is read
            image, target, _ = self._memo[i]
            proc_name, idx = self.frames[i]
            self._memo[i] = (image, target, torch.from_numpy(self.letterbox(i).labels(
                self.renders.labels(proc_name, idx)).astype(np.int64)))
        return self._memo[i]

    def with_renders(self, renders) -> FrameSet:
        """The same frames with R read from ``renders`` (e.g. the closed loop's corrected renders); the images
        (and targets) already loaded are kept, not decoded again."""
        other = copy.copy(self)
        other.renders = renders
        other._memo = {i: (image, target, None) for i, (image, target, _) in self._memo.items()}
        return other

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Item ``key``: an index, or ``(index, seed)`` from :class:`tipseg.data.sampler.EpochSampler`, whose
        seed alone then draws the item's augmentation (the global RNG is left as it was)."""
        i, seed = key if isinstance(key, tuple) else (key, None)
        image, target, render = self._load(i)
        if self.rerender is not None and seed is not None:
            fresh = self.rerender(*self.frames[i], np.random.default_rng([seed, 1]))
            if fresh is not None:
                render = torch.from_numpy(self.letterbox(i).labels(fresh).astype(np.int64))
        if self.augment is not None and seed is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                image, target, render = self.augment(image, target, render)
        elif self.augment is not None:
            image, target, render = self.augment(image, target, render)
        item = {"image": normalise(image), "render": render, "index": i}
        if target is not None:
            item["target"] = target
        return item
