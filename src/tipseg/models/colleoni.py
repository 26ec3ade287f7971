"""Early-fusion baseline of Colleoni et al.: image + rendered part mask R at the input of a U-Net.

``Colleoni(cfg)`` follows Colleoni, Edwards and Stoyanov ("Synthetic and Real Inputs for Tool
Segmentation in Robotic Surgery", MICCAI 2020): the kinematics enter by early fusion, the image
(3 channels) and the one-hot R (4 channels, :func:`render_one_hot`) concatenated into a 7-channel
input of a segmentation_models_pytorch ``Unet`` with ResNet encoder ``cfg.backbone``, randomly
initialised (no downloads), 4 classes. It needs ``render`` (a ``ValueError`` without it), returns
:class:`VKGLOutput` with just ``logits``, and is trained with the same labels (0 background, 1 base,
2 wrist, 3 tip), loss (``VKGLLoss``: only its L_seg term applies) and schedule as VKGL. H and W must
be multiples of 32.
"""

from __future__ import annotations

import segmentation_models_pytorch as smp
import torch

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, SegmentationModel, VKGLOutput, render_one_hot
from tipseg.models.pretrained import load_smp_encoder_weights, smp_encoder_name


class Colleoni(SegmentationModel):
    """``forward(image, render) -> VKGLOutput``; image (B, 3, H, W) float, render (B, H, W) int64 0..3."""

    name = "colleoni"
    takes_render = True

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.net = smp.Unet(smp_encoder_name(cfg.backbone), encoder_weights=None, in_channels=3 + NUM_CLASSES,
                            classes=NUM_CLASSES)
        if cfg.backbone_weights is not None:
            load_smp_encoder_weights(self.net, cfg.backbone, cfg.backbone_weights, 3 + NUM_CLASSES)

    def segment(self, image: torch.Tensor, render: torch.Tensor | None) -> VKGLOutput:
        x = torch.cat([image, render_one_hot(render, image.dtype)], dim=1)
        return VKGLOutput(self.net(x))
