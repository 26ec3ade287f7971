"""The visual-kinematics graph network (VKGL) and its Table III ablations.

Two branches of the same shape with their own weights: the image branch on the ImageNet-normalised
frame I, the kinematics branch on R, the one-hot part mask rendered from the robot kinematics::

    F,  skips = E_img(I)          G  = PartGraph_img(F)   ->  F'  = F  * a,   nodes H,  ds masks
    F_k, _    = E_kin(onehot(R))  G' = PartGraph_kin(F_k) ->  F_k' = F_k * a', nodes H', ds masks
    Z         = ConvBNReLU_1x1([F' ; F_k'])                 (fusion, C channels)
    logits    = Head(Decoder(Z, skips))                     (B, 4, H, W): bg, base, wrist, tip

Fusion: concatenation followed by a learned 1x1 conv-BN-ReLU (the paper does not specify it); the
decoder takes its skips from the image encoder only, because the rendered mask's fine detail is its
outline, which the kinematics errors shift by tens of pixels. With ``kin_skips`` (beyond the paper) the
decoder also gets R at every scale, each part gated by a per-frame trust (:mod:`tipseg.models.render_gate`)::

    t         = Trust(onehot(R), ds_img, H, H')         (B, 3), without graphs t = 1
    logits    = Head(Decoder(Z, skips, guide = R~(t)))

(with ``trust_stride`` 4 the trust reads ``P4 = FinePartHead(s2, F')`` instead of ``ds_img``). With
``early_fusion`` (beyond the paper) the image encoder takes Colleoni's input, ``E_img([I ; onehot(R)])``, so R
reaches every encoder stage and skip as in early fusion, and the kinematics branch and graphs stay. With
``image_fallback`` (beyond the paper, :mod:`tipseg.models.fallback`) a second decoder on the image branch alone gives
``L_img``, and a per-pixel selector mixes the two answers::

    logits    = log( s softmax(L_kin) + (1 - s) softmax(L_img) ),   s = Select(L_kin, L_img, onehot(R))

(``fallback_network`` ``unet``: ``L_img`` from a whole U-Net of the baseline's kind on the image instead.)

Ablations remove modules (not just losses): ``vis`` has neither the kinematics branch nor the graphs; ``vis+kin``
fuses the raw encoder features; ``full`` has the same modules as ``vis+kin+gcn`` and adds the contrastive loss.
"""

from __future__ import annotations

import torch
from segmentation_models_pytorch.base import SegmentationHead
from segmentation_models_pytorch.base.modules import Conv2dReLU
from torch import nn

from tipseg.config import ModelConfig
from tipseg.models.base import NUM_CLASSES, SegmentationModel, VKGLOutput, render_one_hot
from tipseg.models.decoder import CascadedDecoder
from tipseg.models.encoder import HybridEncoder
from tipseg.models.fallback import OutputSelect, mix_logits
from tipseg.models.part_graph import PartGraph
from tipseg.models.render_gate import FinePartHead, RenderTrust, gate_render
from tipseg.models.unet import UNet


def _encoder(cfg: ModelConfig, in_channels: int, image_first: bool | None = None) -> HybridEncoder:
    return HybridEncoder(
        in_channels,
        cfg.embed_dim,
        cfg.transformer_layers,
        cfg.num_heads,
        grid_size=cfg.input_size // 16,
        mlp_ratio=cfg.mlp_ratio,
        dropout=cfg.dropout,
        backbone=cfg.backbone,
        backbone_weights=cfg.backbone_weights,
        image_first=image_first,
    )


class VKGL(SegmentationModel):
    """``forward(image, render) -> VKGLOutput``; image (B, 3, H, W) float, render (B, H, W) int64."""

    name = "vkgl"
    takes_render = True

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        c = cfg.embed_dim
        self.early_fusion = cfg.early_fusion and cfg.uses_kinematics
        self.image_encoder = _encoder(cfg, 3 + NUM_CLASSES if self.early_fusion else 3, image_first=True)
        self.image_graph = PartGraph(c, cfg.gcn_layers) if cfg.uses_graph else None
        self.kin_encoder = _encoder(cfg, NUM_CLASSES) if cfg.uses_kinematics else None
        self.kin_graph = PartGraph(c, cfg.gcn_layers) if cfg.uses_kinematics and cfg.uses_graph else None
        self.fusion = Conv2dReLU(2 * c, c, kernel_size=1) if cfg.uses_kinematics else None
        skips = cfg.kin_skips and cfg.uses_kinematics
        self.trust = RenderTrust(c // 3) if skips and cfg.uses_graph else None
        self.fine_head = (FinePartHead(self.image_encoder.skip_channels[1], c)
                          if self.trust is not None and cfg.trust_stride == 4 else None)
        self.decoder = CascadedDecoder(c, self.image_encoder.skip_channels, cfg.decoder_channels,
                                       guide_channels=NUM_CLASSES if skips else 0)
        self.head = SegmentationHead(self.decoder.out_channels, NUM_CLASSES, kernel_size=3)
        fallback = cfg.image_fallback and cfg.uses_kinematics
        own = fallback and cfg.fallback_network == "decoder"
        self.image_decoder = CascadedDecoder(c, self.image_encoder.skip_channels, cfg.decoder_channels) if own else None
        self.image_head = SegmentationHead(self.image_decoder.out_channels, NUM_CLASSES, kernel_size=3) if own else None
        # fallback_network "unet": the image-only answer is the U-Net baseline itself (its own pretrained encoder)
        self.image_net = UNet(cfg) if fallback and not own else None
        self.select = OutputSelect(NUM_CLASSES) if fallback else None

    @classmethod
    def uses_kinematics(cls, cfg: ModelConfig) -> bool:
        """Whether the variant has the kinematics branch (``vis+kin``, ``vis+kin+gcn``, ``full``)."""
        return cfg.uses_kinematics

    def describe(self) -> str:
        return f"variant {self.cfg.variant!r}"

    def segment(self, image: torch.Tensor, render: torch.Tensor | None) -> VKGLOutput:
        one_hot = render_one_hot(render, image.dtype) if self.kin_encoder is not None else None
        f, skips = self.image_encoder(torch.cat([image, one_hot], dim=1) if self.early_fusion else image)
        ds_img = ds_kin = nodes_img = nodes_kin = guide = trust = ds_fine = None
        if self.image_graph is not None:
            f, nodes_img, ds_img = self.image_graph(f)
        if self.fine_head is not None:
            ds_fine = self.fine_head(skips[1], f)
        f_img = f
        if self.kin_encoder is not None:
            f_kin, _ = self.kin_encoder(one_hot)
            if self.kin_graph is not None:
                f_kin, nodes_kin, ds_kin = self.kin_graph(f_kin)
            f = self.fusion(torch.cat([f, f_kin], dim=1))
            if self.decoder.guide_channels:
                masks = ds_fine if ds_fine is not None else ds_img
                trust = self.trust(one_hot, masks, nodes_img, nodes_kin) if self.trust is not None else None
                guide = gate_render(one_hot, trust)
        logits = self.head(self.decoder(f, skips, image.shape[-2:], guide))
        if self.select is None:
            return VKGLOutput(logits, ds_img, ds_kin, nodes_img, nodes_kin, trust, ds_fine)
        logits_img = (self.image_net(image).logits if self.image_net is not None
                      else self.image_head(self.image_decoder(f_img, skips, image.shape[-2:])))
        s = self.select(logits, logits_img, one_hot)
        return VKGLOutput(mix_logits(logits, logits_img, s), ds_img, ds_kin, nodes_img, nodes_kin, trust, ds_fine,
                          logits, logits_img, s)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
