"""Five-stage cascaded decoder (paper section II-D) from stride 16 to full resolution.

Stage 1 refines the fused bottleneck at stride 16 (TransUNet's "conv_more"); stages 2-5 are smp's
U-Net decoder blocks (upsample, concatenate the image encoder's skip, two conv-BN-ReLU)::

    x1 = ConvBNReLU(F_fused)                          H/16
    x2 = Up(x1, s3)   x3 = Up(x2, s2)   x4 = Up(x3, s1)   x5 = Up(x4)    H/8, H/4, H/2, H
    logits = Conv3x3(x5)                              (B, 4, H, W)

With a ``guide`` (``guide_channels`` > 0; the gated render R~ of :mod:`tipseg.models.render_gate`), each
stage's skip is ``[s ; area(guide)]`` at its scale, and the last stage, which has no skip, takes the guide
at full resolution.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from segmentation_models_pytorch.base.modules import Conv2dReLU
from segmentation_models_pytorch.decoders.unet.decoder import UnetDecoderBlock
from torch import nn


class CascadedDecoder(nn.Module):
    """``in_channels`` at stride 16, ``skip_channels`` of [s1, s2, s3], five ``decoder_channels``."""

    def __init__(self, in_channels: int, skip_channels: Sequence[int], decoder_channels: Sequence[int],
                 guide_channels: int = 0):
        super().__init__()
        if len(decoder_channels) != 5 or len(skip_channels) != 3:
            raise ValueError("the decoder has 5 stages and takes 3 skips")
        self.stage1 = Conv2dReLU(in_channels, decoder_channels[0], kernel_size=3, padding=1)
        self.guide_channels = guide_channels
        # s3 (H/8), s2 (H/4), s1 (H/2), none (H); each with the guide's channels beside it
        skips = [c + guide_channels for c in reversed(skip_channels)] + [guide_channels]
        self.blocks = nn.ModuleList(
            UnetDecoderBlock(decoder_channels[i], skips[i], decoder_channels[i + 1], interpolation_mode="bilinear")
            for i in range(4)
        )
        self.out_channels = decoder_channels[-1]

    def forward(self, f: torch.Tensor, skips: Sequence[torch.Tensor], out_size: Sequence[int],
                guide: torch.Tensor | None = None) -> torch.Tensor:
        if (guide is None) != (self.guide_channels == 0):
            raise ValueError(f"this decoder takes a guide of {self.guide_channels} channels; got "
                             f"{None if guide is None else tuple(guide.shape)}")
        x = self.stage1(f)
        skip_list: list[torch.Tensor | None] = list(reversed(skips)) + [None]
        sizes = [s.shape[-2:] for s in reversed(skips)] + [tuple(out_size)]
        if guide is not None:
            skip_list = [g if s is None else torch.cat([s, g], dim=1) for s, g in
                         zip(skip_list, (F.interpolate(guide, size=hw, mode="area") for hw in sizes))]
        for block, skip, (h, w) in zip(self.blocks, skip_list, sizes):
            x = block(x, h, w, skip_connection=skip)
        return x
