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

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, ImageOnlyModel
from tipseg.models.pretrained import load_smp_encoder_weights, smp_encoder_name


class DeepLabV3(ImageOnlyModel):
    """``forward(image, render=None) -> VKGLOutput``; image (B, 3, H, W), render ignored."""

    name = "deeplabv3"

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.net = smp.DeepLabV3(smp_encoder_name(cfg.backbone), encoder_weights=None, in_channels=3, classes=NUM_CLASSES)
        if cfg.backbone_weights is not None:
            load_smp_encoder_weights(self.net, cfg.backbone, cfg.backbone_weights, 3)
