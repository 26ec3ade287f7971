"""Hybrid CNN-transformer encoder (paper section II-A), one per branch.

ResNet stages 1-3 (stride 16; with ``backbone efficientnet_lite0`` timm's EfficientNet-Lite0 up to stride 16,
skips of 16, 24 and 40 channels) give local features and the skips; a 1x1 projection to C channels and
L pre-norm transformer layers (scaled-dot-product attention) give every position a global context::

    s1 = stem(x)            (B, 64,  H/2,  W/2)
    s2 = layer1(pool(s1))   (B, 64,  H/4,  W/4)
    s3 = layer2(s2)         (B, 128, H/8,  W/8)
    z0 = proj(layer3(s3)) + E_pos                    tokens (B, HW/256, C)
    z_l = z_{l-1} + MSA(LN(z_{l-1})),  z_l = z_l + MLP(LN(z_l)),  l = 1..L
    F   = LN(z_L) reshaped to (B, C, H/16, W/16)

E_pos is learned on the preset's grid (input_size/16)^2 and resampled bicubically by timm when the
input size differs, so a model trained at one size runs at another.
"""

from __future__ import annotations

import torch
import torchvision
from timm.layers import resample_abs_pos_embed, trunc_normal_
from timm.models.vision_transformer import Block
from torch import nn

from tipseg.models.pretrained import load_encoder_weights

SKIP_CHANNELS = {"resnet18": (64, 64, 128), "resnet34": (64, 64, 128), "efficientnet_lite0": (16, 24, 40)}
"""Channels of the skips (stride 2, 4, 8) of each backbone."""

TRUNK_CHANNELS = {"resnet18": 256, "resnet34": 256, "efficientnet_lite0": 112}
"""Channels of the backbone's stride-16 output (ResNet layer3; EfficientNet-Lite0 stage 5)."""


class HybridEncoder(nn.Module):
    """ResNet stages 1-3 + transformer; returns ``F`` (B, C, H/16, W/16) and the skips [s1, s2, s3].

    ``in_channels`` is 3 for the image branch and 4 (one-hot part labels) for the kinematics branch, 7 for an
    image branch that also takes R (``early_fusion``). ``image_first``: whether the first 3 input channels are
    the image, so pretrained weights fill their part of the stem (default: ``in_channels == 3``).
    """

    def __init__(
        self,
        in_channels: int,
        embed_dim: int,
        depth: int,
        num_heads: int,
        grid_size: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        backbone: str = "resnet34",
        backbone_weights: str | None = None,
        image_first: bool | None = None,
    ):
        super().__init__()
        if backbone.startswith("resnet"):  # the modules keep the names of the first checkpoints
            trunk = getattr(torchvision.models, backbone)(weights=None)
            if in_channels != 3:
                trunk.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
            self.stem = nn.Sequential(trunk.conv1, trunk.bn1, trunk.relu)
            self.pool = trunk.maxpool
            self.layer1, self.layer2, self.layer3 = trunk.layer1, trunk.layer2, trunk.layer3
            self.features = None
        else:  # a timm backbone's features at strides 2, 4, 8 and 16
            import timm

            trunk = self.features = timm.create_model(backbone, pretrained=False, features_only=True,
                                                      out_indices=(0, 1, 2, 3), in_chans=in_channels)
        if backbone_weights is not None:
            # the image branch loads the stem's image channels; the kinematics branch (R only) keeps its own
            first = in_channels == 3 if image_first is None else image_first
            load_encoder_weights(trunk, backbone, backbone_weights, in_channels, image_first=first)
        self.proj = nn.Conv2d(TRUNK_CHANNELS[backbone], embed_dim, kernel_size=1)

        self.grid_size = (grid_size, grid_size)
        self.pos_embed = nn.Parameter(torch.zeros(1, grid_size * grid_size, embed_dim))
        trunc_normal_(self.pos_embed, std=0.02)
        # timm's pre-norm ViT blocks attend with F.scaled_dot_product_attention (SDPA) in training and
        # inference alike (nn.TransformerEncoder's inference fast path falls back to bmm + softmax).
        self.transformer = nn.Sequential(
            *[Block(embed_dim, num_heads, mlp_ratio, qkv_bias=True, proj_drop=dropout, attn_drop=dropout)
              for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim) if depth > 0 else nn.Identity()
        self.out_channels = embed_dim
        self.skip_channels = SKIP_CHANNELS[backbone]

    def _position_embedding(self, h: int, w: int) -> torch.Tensor:
        """E_pos on an (h, w) token grid. Outside training the resampled table is cached per grid (keyed by
        the parameter's version, so loading weights invalidates it): inference skips the bicubic resample,
        and an ONNX export traced after one warm-up call sees a constant (ONNX has no antialiased bicubic)."""
        if (h, w) == self.grid_size:
            return self.pos_embed
        if self.training or torch.is_grad_enabled() and self.pos_embed.requires_grad:
            return resample_abs_pos_embed(self.pos_embed, [h, w], old_size=list(self.grid_size), num_prefix_tokens=0)
        key = (h, w, self.pos_embed._version, self.pos_embed.data_ptr())
        cache = self.__dict__.setdefault("_pos_cache", {})
        if key not in cache:
            cache.clear()
            with torch.inference_mode(False), torch.no_grad():  # a normal tensor: usable by TENT's backward too
                cache[key] = resample_abs_pos_embed(self.pos_embed, [h, w], old_size=list(self.grid_size),
                                                    num_prefix_tokens=0)
        return cache[key]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if self.features is not None:
            s1, s2, s3, f = self.features(x)
        else:
            s1 = self.stem(x)
            s2 = self.layer1(self.pool(s1))
            s3 = self.layer2(s2)
            f = self.layer3(s3)
        f = self.proj(f)
        b, c, h, w = f.shape
        tokens = f.flatten(2).transpose(1, 2)
        pos = self._position_embedding(h, w)
        tokens = self.norm(self.transformer(tokens + pos))
        f = tokens.transpose(1, 2).reshape(b, c, h, w)
        return f, [s1, s2, s3]
