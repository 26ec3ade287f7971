"""Baselines with the VKGL interface: ``forward(image, render=None) -> VKGLOutput`` (render ignored)."""

from __future__ import annotations

import segmentation_models_pytorch as smp
import torch
from torch import nn

from tipseg.models.vkgl import NUM_CLASSES, VKGLOutput


class UnetBaseline(nn.Module):
    """smp ``Unet`` (randomly initialised encoder, no downloads), image only; input side a multiple of 32."""

    def __init__(self, encoder_name: str = "resnet34"):
        super().__init__()
        self.net = smp.Unet(encoder_name, encoder_weights=None, in_channels=3, classes=NUM_CLASSES)

    def forward(self, image: torch.Tensor, render: torch.Tensor | None = None) -> VKGLOutput:
        return VKGLOutput(self.net(image))
