"""Hybrid CNN-transformer encoder (paper section II-A), one per branch.

ResNet stages 1-3 (stride 16) give local features and the skips; a 1x1 projection to C channels and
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

from pathlib import Path

import torch
import torchvision
from timm.layers import resample_abs_pos_embed, trunc_normal_
from timm.models.vision_transformer import Block
from torch import nn

from tipseg.errors import TipsegError

SKIP_CHANNELS = (64, 64, 128)
"""Channels of the skips (stride 2, 4, 8) of ResNet-18/34."""


def _load_backbone_weights(resnet: nn.Module, path: str | Path, in_channels: int) -> None:
    """Load a local torchvision ResNet state dict; the classifier (and, for a non-RGB input, conv1) is skipped."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise TipsegError("backbone weights file not found", path) from None
    except Exception as err:  # noqa: BLE001 - any unreadable file is the user's input problem
        raise TipsegError(f"cannot read backbone weights ({err})", path) from None
    if not isinstance(state, dict):
        raise TipsegError("backbone weights must be a state dict", path)
    skip = ("fc.",) + (("conv1.",) if in_channels != 3 else ())
    state = {k: v for k, v in state.items() if not k.startswith(skip)}
    wanted = {k for k in resnet.state_dict() if not k.startswith(skip)}
    missing = sorted(wanted - set(state))
    if missing:
        raise TipsegError(f"backbone weights lack {len(missing)} tensors, e.g. {missing[0]!r}", path)
    try:
        resnet.load_state_dict(state, strict=False)
    except RuntimeError as err:
        raise TipsegError(f"backbone weights do not fit: {str(err).splitlines()[-1].strip()}", path) from None


class HybridEncoder(nn.Module):
    """ResNet stages 1-3 + transformer; returns ``F`` (B, C, H/16, W/16) and the skips [s1, s2, s3].

    ``in_channels`` is 3 for the image branch and 4 (one-hot part labels) for the kinematics branch.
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
        backbone_weights: str | Path | None = None,
    ):
        super().__init__()
        resnet = getattr(torchvision.models, backbone)(weights=None)
        if in_channels != 3:
            resnet.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        if backbone_weights is not None:
            _load_backbone_weights(resnet, backbone_weights, in_channels)
        self.stem = nn.Sequential(resnet.conv1, resnet.bn1, resnet.relu)
        self.pool = resnet.maxpool
        self.layer1, self.layer2, self.layer3 = resnet.layer1, resnet.layer2, resnet.layer3
        self.proj = nn.Conv2d(256, embed_dim, kernel_size=1)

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
        self.skip_channels = SKIP_CHANNELS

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
        s1 = self.stem(x)
        s2 = self.layer1(self.pool(s1))
        s3 = self.layer2(s2)
        f = self.proj(self.layer3(s3))
        b, c, h, w = f.shape
        tokens = f.flatten(2).transpose(1, 2)
        pos = self._position_embedding(h, w)
        tokens = self.norm(self.transformer(tokens + pos))
        f = tokens.transpose(1, 2).reshape(b, c, h, w)
        return f, [s1, s2, s3]
