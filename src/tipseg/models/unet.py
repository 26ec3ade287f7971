"""U-Net baseline: image only, same interface as VKGL.

``UNet(cfg)`` is the U-Net of Ronneberger et al. ("U-Net: Convolutional Networks for Biomedical
Image Segmentation", MICCAI 2015) as built by segmentation_models_pytorch (``smp.Unet``), with the
ResNet encoder ``cfg.backbone`` (resnet18 in the cpu/tiny presets, resnet34 in paper) randomly
initialised (no downloads) and a 4-class head. It sees the image only (``render`` is accepted and
ignored), returns :class:`VKGLOutput` with just ``logits``, and is trained with the same labels
(0 background, 1 base, 2 wrist, 3 tip), loss (``VKGLLoss``: only its L_seg term applies) and
schedule as VKGL. H and W must be multiples of 32.
"""

from __future__ import annotations

import segmentation_models_pytorch as smp
import torch
from torch import nn

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, ImageOnlyModel, VKGLOutput
from tipseg.models.pretrained import load_smp_encoder_weights, smp_encoder_name


class UnetBaseline(nn.Module):
    """smp ``Unet`` with encoder ``encoder_name`` (random init), image only; H, W multiples of 32."""

    def __init__(self, encoder_name: str = "resnet34"):
        super().__init__()
        self.net = smp.Unet(encoder_name, encoder_weights=None, in_channels=3, classes=NUM_CLASSES)

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None) -> VKGLOutput:
        return VKGLOutput(self.net(image))


class UNet(ImageOnlyModel):
    """The benchmark's U-Net for a :class:`ModelConfig`: ``smp.Unet(cfg.backbone)``, image only."""

    name = "unet"

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.net = smp.Unet(smp_encoder_name(cfg.backbone), encoder_weights=None, in_channels=3, classes=NUM_CLASSES)
        if cfg.backbone_weights is not None:
            load_smp_encoder_weights(self.net, cfg.backbone, cfg.backbone_weights, 3)
