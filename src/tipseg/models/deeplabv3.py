"""DeepLabV3 baseline: image only, same interface as VKGL.

``DeepLabV3(cfg)`` is DeepLabV3 of Chen et al. ("Rethinking Atrous Convolution for Semantic Image
Segmentation", arXiv:1706.05587, 2017) as built by segmentation_models_pytorch (``smp.DeepLabV3``:
dilated ResNet encoder ``cfg.backbone`` at output stride 8, ASPP head, bilinear x8 upsampling),
randomly initialised (no downloads), 4 classes. It sees the image only (``render`` is accepted and
ignored), returns :class:`VKGLOutput` with just ``logits``, and is trained with the same labels
(0 background, 1 base, 2 wrist, 3 tip), loss (``VKGLLoss``: only its L_seg term applies) and
schedule as VKGL. H and W must be multiples of 32.
"""

from __future__ import annotations

import segmentation_models_pytorch as smp
import torch
from torch import nn

from tipseg.config import ModelConfig
from tipseg.models.vkgl import NUM_CLASSES, VKGLOutput


class DeepLabV3(nn.Module):
    """``forward(image, render=None) -> VKGLOutput``; image (B, 3, H, W), render ignored."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.net = smp.DeepLabV3(cfg.backbone, encoder_weights=None, in_channels=3, classes=NUM_CLASSES)

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None) -> VKGLOutput:
        return VKGLOutput(self.net(image))
