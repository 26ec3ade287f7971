"""Per-frame trust in each part of the render R, and R so gated at every decoder scale (``kin_skips``).

The paper's network sees R once, at stride 16, and its decoder's skips carry the image only; early fusion
(Colleoni) sees R at full resolution and beats it. Here the decoder gets R at every scale, each part's
channel scaled by how far this frame's render of that part can be trusted. The image graph's deep-supervision
heads predict each part's mask from the image alone; where R agrees with them, R is likely right, where it
does not (a kinematics error), less so. Per part v (base, wrist, tip)::

    p_v     = sigmoid(ds_v)                     the image graph's mask of part v (stride 16)
    r_v     = avgpool(1[R = v])                 R's share of part v in each stride-16 cell
    agree_v = 2 sum(p_v r_v) / (sum p_v + sum r_v + 0.1)   (sums over the stride-16 cells)
    t_v     = sigmoid(a_v agree_v + w_v . [h_v ; h'_v] + b_v)      h, h': the two graphs' nodes of part v
    R~      = [1[R = 0] ; t_base 1[R = base] ; t_wrist 1[R = wrist] ; t_tip 1[R = tip]]

and the decoder concatenates R~, area-resampled, to its skip at every scale (and at full resolution, where it
has none). With ``trust_stride`` 4, ``p_v`` comes from :class:`FinePartHead` at stride 4 instead, and the sums run
over its cells. Written by hand: no library has a per-part gate of a rendered prior; the agreement is a soft
Dice (MONAI's DiceLoss computes the same sums, but as a loss over a batch rather than a per-sample feature).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from tipseg.models.part_graph import NUM_PARTS


class FinePartHead(nn.Module):
    """Image-only part logits at stride 4 for the trust's agreement (``trust_stride`` 4): the encoder's stride-4
    skip beside the image graph's features (stride 16, brought up bilinearly)::

        P4 = Conv1x1(ReLU(BN(Conv3x3([s2 ; up(Conv1x1(F'))]))))        (B, 3, H/4, W/4), one logit per part

    At the cpu preset a tip covers a few stride-4 cells, where it is smaller than one stride-16 cell."""

    def __init__(self, skip_channels: int, feature_channels: int, width: int = 32):
        super().__init__()
        self.reduce = nn.Conv2d(feature_channels, width, kernel_size=1)
        self.mix = nn.Sequential(nn.Conv2d(skip_channels + width, width, 3, padding=1, bias=False),
                                 nn.BatchNorm2d(width), nn.ReLU(inplace=True))
        self.out = nn.Conv2d(width, NUM_PARTS, kernel_size=1)

    def forward(self, skip: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(self.reduce(features), size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.mix(torch.cat([skip, up], dim=1)))


class RenderTrust(nn.Module):
    """``trust(render_one_hot, ds_logits, nodes_img, nodes_kin) -> (B, 3)`` in (0, 1), one per part."""

    def __init__(self, node_dim: int):
        super().__init__()
        self.agree_weight = nn.Parameter(torch.full((NUM_PARTS,), 4.0))
        self.bias = nn.Parameter(torch.full((NUM_PARTS,), -1.0))
        # one linear map per part from its two nodes (zero at start: trust begins as agreement alone)
        self.node_weight = nn.Parameter(torch.zeros(NUM_PARTS, 2 * node_dim))

    @staticmethod
    def agreement(one_hot: torch.Tensor, ds_logits: torch.Tensor) -> torch.Tensor:
        """Soft Dice per sample and part (B, 3) between the image graph's masks and R's parts."""
        r = F.adaptive_avg_pool2d(one_hot[:, 1:], ds_logits.shape[-2:])
        p = torch.sigmoid(ds_logits)
        return 2 * (p * r).sum((2, 3)) / (p.sum((2, 3)) + r.sum((2, 3)) + 0.1)

    def forward(self, one_hot: torch.Tensor, ds_logits: torch.Tensor, nodes_img: torch.Tensor,
                nodes_kin: torch.Tensor) -> torch.Tensor:
        nodes = torch.cat([nodes_img, nodes_kin], dim=-1)  # (B, 3, 2D)
        logit = self.agree_weight * self.agreement(one_hot, ds_logits) + (nodes * self.node_weight).sum(-1) + self.bias
        return torch.sigmoid(logit)


def gate_render(one_hot: torch.Tensor, trust: torch.Tensor | None) -> torch.Tensor:
    """R~: the one-hot render (B, 4, H, W) with part v's channel scaled by ``trust[:, v]`` (background kept)."""
    if trust is None:
        return one_hot
    scale = torch.cat([torch.ones_like(trust[:, :1]), trust], dim=1)  # (B, 4)
    return one_hot * scale[:, :, None, None]
