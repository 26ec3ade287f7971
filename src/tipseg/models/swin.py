"""Swin Transformer + UPerNet baseline: image only, same interface as VKGL.

``Swin(cfg)`` is Swin-T (Liu et al., "Swin Transformer: Hierarchical Vision Transformer using
Shifted Windows", ICCV 2021; timm ``swin_tiny_patch4_window7_224``, randomly initialised, no
downloads) with a UPerNet decoder (Xiao et al., "Unified Perceptual Parsing for Scene
Understanding", ECCV 2018), both as built by segmentation_models_pytorch
(``smp.UPerNet(encoder_name="tu-swin_tiny_patch4_window7_224")``, 256 decoder channels, no auxiliary
head), 4 classes. It sees the image only (``render`` is accepted and ignored), returns
:class:`VKGLOutput` with just ``logits``, and is trained with the same labels (0 background, 1 base,
2 wrist, 3 tip), loss (``VKGLLoss``: only its L_seg term applies) and schedule as VKGL.

Sizes: timm's Swin fixes its input size at construction (its attention masks and window sizes are
built for it), so the network is built for ``cfg.input_hw`` and accepts exactly that (H, W); any
multiples of 32 work, square or not (checked 32x32 up to 960x960). Stages whose feature map is
smaller than the 7x7 window use a window of the feature size (so the relative-position tables, and
the parameter count, change slightly with the size, e.g. at 64x64); feature maps not divisible by 7
are padded inside timm.
"""

from __future__ import annotations

import segmentation_models_pytorch as smp
import torch

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, ImageOnlyModel, VKGLOutput

SWIN_ENCODER = "tu-swin_tiny_patch4_window7_224"


class Swin(ImageOnlyModel):
    """``forward(image, render=None) -> VKGLOutput``; image (B, 3, *cfg.input_hw), render ignored.

    Its encoder is smp's Swin-T, from scratch: ``backbone`` and ``backbone_weights`` (the CNN encoder of
    the other methods, pretrained in the cpu preset) do not apply to it; ``tipseg train`` / ``cv`` refuse
    ``--backbone-weights`` given for it."""

    name = "swin"
    no_backbone = "has its own transformer encoder, no ResNet or EfficientNet backbone to load them into (it trains from scratch)"

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.input_hw = cfg.input_hw
        self.net = smp.UPerNet(
            encoder_name=SWIN_ENCODER, encoder_weights=None, in_channels=3, classes=NUM_CLASSES,
            img_size=self.input_hw,
        )

    def segment(self, image: torch.Tensor, render: torch.Tensor | None) -> VKGLOutput:
        if tuple(image.shape[-2:]) != self.input_hw:
            raise ValueError(
                f"Swin was built for input {self.input_hw[0]}x{self.input_hw[1]} (H x W), "
                f"got {image.shape[-2]}x{image.shape[-1]}"
            )
        return super().segment(image, render)
