"""The contract every method keeps, in one base class (as smp's ``SegmentationModel`` is for its models).

::

    out = model(image, render)     image  (B, 3, H, W) float, ImageNet-normalised RGB
                                   render (B, H, W) int64 part labels 0..3 rendered from the kinematics (R),
                                          or None for a method that does not take R
    out.logits                     (B, 4, H, W): background, base, wrist, tip (the label-id contract)

A method is a subclass of :class:`SegmentationModel` that

* sets ``name`` (its name in ``--methods`` and in result files) and ``takes_render`` (whether it can take R;
  :meth:`SegmentationModel.uses_kinematics` says whether a given config does),
* builds itself from a :class:`tipseg.config.ModelConfig` (``__init__(cfg)``), and
* implements :meth:`SegmentationModel.segment`; ``forward`` checks R first (present and the image's size when
  the method uses it) and then calls it.

:class:`ImageOnlyModel` is the base of the image-only baselines: one network ``self.net`` from image to
logits. The registry of methods is :mod:`tipseg.models.registry` (docs/extending.md: how to add one).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from tipseg.config import ModelConfig
from tipseg.parts import PART_IDS

NUM_CLASSES = 1 + len(PART_IDS)
"""Output classes: 0 background, 1 base, 2 wrist, 3 tip (the label-id contract)."""


class VKGLOutput(NamedTuple):
    """What every network returns; fields a method or variant does not compute are None."""

    logits: torch.Tensor  # (B, 4, H, W)
    ds_img: torch.Tensor | None = None  # (B, 3, H/16, W/16) deep-supervision logits of G's partitions (VKGL)
    ds_kin: torch.Tensor | None = None  # (B, 3, H/16, W/16) the same for G'
    nodes_img: torch.Tensor | None = None  # (B, 3, C/3) node states of G (base, wrist, tip)
    nodes_kin: torch.Tensor | None = None  # (B, 3, C/3) node states of G'
    trust: torch.Tensor | None = None  # (B, 3) the skips' per-part trust in R, in (0, 1) (kin_skips)
    ds_fine: torch.Tensor | None = None  # (B, 3, H/4, W/4) the image-only part logits the trust reads (trust_stride 4)
    logits_kin: torch.Tensor | None = None  # (B, 4, H, W) the R-guided branch's logits (image_fallback)
    logits_img: torch.Tensor | None = None  # (B, 4, H, W) the image branch's own logits (image_fallback)
    select: torch.Tensor | None = None  # (B, 1, H, W) the R-guided branch's weight s in the mixture (image_fallback)


def render_one_hot(render: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, H, W) int64 part labels 0..3 -> (B, 4, H, W) one-hot (channels-last strided, as conv likes)."""
    return F.one_hot(render, NUM_CLASSES).permute(0, 3, 1, 2).to(dtype)


class SegmentationModel(nn.Module):
    """Base of every method: ``model(image, render) -> VKGLOutput`` (see the module docstring)."""

    name: ClassVar[str]  #: the method's name (the registry's key)
    takes_render: ClassVar[bool] = False  #: whether the method can take R
    #: None: its encoder is the CNN of ``cfg.backbone`` (pretrained weights load into it); else why it is not
    no_backbone: ClassVar[str | None] = None

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg

    @classmethod
    def uses_kinematics(cls, cfg: ModelConfig) -> bool:
        """Whether the network built from ``cfg`` needs R (a method that takes R: always, unless overridden)."""
        return cls.takes_render

    def describe(self) -> str:
        """How error messages name this network."""
        return self.name

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None) -> VKGLOutput:
        if self.uses_kinematics(self.cfg):
            if render is None:
                raise ValueError(f"{self.describe()} needs the rendered part mask (render); got None")
            if render.shape != (image.shape[0], *image.shape[-2:]):
                raise ValueError(f"render shape {tuple(render.shape)} does not match image {tuple(image.shape)}")
        return self.segment(image, render)

    def segment(self, image: torch.Tensor, render: torch.Tensor | None) -> VKGLOutput:
        """The method's own forward pass (``render`` already checked)."""
        raise NotImplementedError


class ImageOnlyModel(SegmentationModel):
    """An image-only method: ``self.net`` maps the image to logits; R is accepted and ignored."""

    net: nn.Module

    def segment(self, image: torch.Tensor, render: torch.Tensor | None) -> VKGLOutput:
        return VKGLOutput(self.net(image))
