"""Training losses of the visual-kinematics graph network (paper section II-C, equation 3).

    L = L_seg + lambda1 * L_nc + lambda2 * L_ds            (lambda1 = 1, lambda2 = 0.05 in the paper)

* ``L_seg``: cross entropy over the 4 classes + soft Dice over the 3 parts (MONAI ``DiceCELoss``).
* ``L_ds``: per partition head of the image graph G (and of G' too with ``ds_kinematics``; the
  paper writes ``L_ds(F_I, y)``), binary CE + Dice between the head's logits (bilinearly
  upsampled to the label size) and the binary mask of its own part.
* ``L_nc``: the node-wise contrastive loss (InfoNCE) between image graph G and kinematics graph G'.
  For anchor node v of G its positive is node v of G', its negatives the other parts' nodes of G'
  (and symmetrically with G' as the anchor graph)::

      l(h_v, h'_.) = -log( exp(s(h_v, h'_v) / tau) / sum_{u in V} exp(s(h_v, h'_u) / tau) )
      L_nc = mean over the batch and the 2|V| anchors of l(h_v, h'_.) and l(h'_v, h_.)

  with s the raw dot product (``ModelConfig.similarity = "dot"``, equation 3 as the paper writes it)
  or the cosine similarity (``"cosine"``). With ``nc_negatives = "batch"`` the candidates u of an
  anchor are every node of every sample in the batch (its own sample's node v is still the only
  positive), so fixed per-partition slots that ignore the image no longer satisfy the loss.
  A part absent from both the label and R is no anchor (so no positive pair) in that sample; it
  still serves as a negative of the other anchors. (The paper reports failures on missing parts;
  pulling two empty nodes together teaches nothing.)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from monai.losses import DiceCELoss
from torch import nn

from tipseg.config import ModelConfig
from tipseg.models.part_graph import NUM_PARTS
from tipseg.models.vkgl import VKGLOutput


def node_contrastive_loss(
    h_img: torch.Tensor,
    h_kin: torch.Tensor,
    tau: float,
    normalize: bool = True,
    present: torch.Tensor | None = None,
    batch_negatives: bool = False,
) -> torch.Tensor:
    """Equation 3 on node states ``h_img``, ``h_kin`` (B, V, D); ``present`` (B, V) bool masks anchors.

    ``normalize``: cosine similarity instead of the dot product. ``batch_negatives``: the candidates of
    an anchor are all B*V nodes of the other graph in the batch instead of the V of its own sample.
    Returns the mean over the kept anchors (0 when none is kept).
    """
    if h_img.shape != h_kin.shape or h_img.dim() != 3:
        raise ValueError(f"node states must both be (B, V, D); got {tuple(h_img.shape)} and {tuple(h_kin.shape)}")
    if normalize:
        h_img, h_kin = F.normalize(h_img, dim=-1), F.normalize(h_kin, dim=-1)
    b, v, _ = h_img.shape
    # Cross entropy of row v against class v is exactly -log(exp(s_vv) / sum_u exp(s_vu)).
    if batch_negatives:
        a, k = h_img.reshape(b * v, -1), h_kin.reshape(b * v, -1)
        sim = a @ k.T / tau  # (BV, BV): every node of G against every node of G' in the batch
        positives = torch.arange(b * v, device=h_img.device)
        from_img = F.cross_entropy(sim, positives, reduction="none")
        from_kin = F.cross_entropy(sim.T, positives, reduction="none")
    else:
        sim = torch.bmm(h_img, h_kin.transpose(1, 2)) / tau  # (B, V, V): s(h_v, h'_u) / tau
        positives = torch.arange(v, device=h_img.device).repeat(b)
        from_img = F.cross_entropy(sim.reshape(b * v, v), positives, reduction="none")
        from_kin = F.cross_entropy(sim.transpose(1, 2).reshape(b * v, v), positives, reduction="none")
    per_anchor = torch.cat([from_img.reshape(b, v), from_kin.reshape(b, v)], dim=1)  # (B, 2V)
    if present is None:
        return per_anchor.mean()
    if present.shape != (b, v):
        raise ValueError(f"present must be (B, V) = {(b, v)}; got {tuple(present.shape)}")
    keep = present.to(per_anchor.dtype).repeat(1, 2)
    return (per_anchor * keep).sum() / keep.sum().clamp_min(1.0)


def part_presence(target: torch.Tensor, render: torch.Tensor) -> torch.Tensor:
    """(B, 3) bool: part v (label v+1) appears in the label map or in the rendered mask R."""
    parts = torch.arange(1, NUM_PARTS + 1, device=target.device)
    in_label = (target.flatten(1)[:, :, None] == parts).any(dim=1)
    in_render = (render.flatten(1)[:, :, None] == parts).any(dim=1)
    return in_label | in_render


class LossTerms(NamedTuple):
    total: torch.Tensor
    seg: torch.Tensor
    nc: torch.Tensor
    ds: torch.Tensor


class VKGLLoss(nn.Module):
    """``loss(output, target, render) -> LossTerms``; target and render (B, H, W) int64 labels 0..3.

    Terms a variant does not have (no graph: no ``ds``; not ``full``: no ``nc``) are 0.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.tau = cfg.tau
        self.cosine = cfg.similarity == "cosine"
        self.batch_negatives = cfg.nc_negatives == "batch"
        self.ds_kinematics = cfg.ds_kinematics
        self.lambda_nc = cfg.lambda_nc if cfg.uses_contrastive else 0.0
        self.lambda_ds = cfg.lambda_ds
        self.seg_loss = DiceCELoss(include_background=False, to_onehot_y=True, softmax=True)
        # Called on (B*3, 1, H, W): one channel makes MONAI use binary CE (BCE-with-logits) + sigmoid Dice.
        self.ds_loss = DiceCELoss(sigmoid=True)

    def deep_supervision(self, ds_logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Binary CE + Dice of each partition head (B, 3, h, w) against its own part's mask."""
        b = target.shape[0]
        logits = F.interpolate(ds_logits, size=target.shape[-2:], mode="bilinear", align_corners=False)
        masks = F.one_hot(target, NUM_PARTS + 1)[..., 1:].permute(0, 3, 1, 2).to(logits.dtype)
        return self.ds_loss(logits.reshape(b * NUM_PARTS, 1, *target.shape[-2:]),
                            masks.reshape(b * NUM_PARTS, 1, *target.shape[-2:]))

    def forward(self, out: VKGLOutput, target: torch.Tensor, render: torch.Tensor | None = None) -> LossTerms:
        zero = out.logits.new_zeros(())
        seg = self.seg_loss(out.logits, target[:, None])
        # The paper's L_ds(F_I, y): the image graph's heads; the kinematics graph's only on request, so
        # every Table III row with a graph has the same deep-supervision weight lambda_ds.
        ds = self.deep_supervision(out.ds_img, target) if out.ds_img is not None else zero
        if self.ds_kinematics and out.ds_kin is not None:
            ds = ds + self.deep_supervision(out.ds_kin, target)
        nc = zero
        if self.lambda_nc > 0 and out.nodes_img is not None and out.nodes_kin is not None:
            present = part_presence(target, render if render is not None else target)
            nc = node_contrastive_loss(out.nodes_img, out.nodes_kin, self.tau, normalize=self.cosine,
                                       present=present, batch_negatives=self.batch_negatives)
        return LossTerms(seg + self.lambda_nc * nc + self.lambda_ds * ds, seg, nc, ds)
