"""Training losses of the visual-kinematics graph network (paper section II-C, equation 3).

    L = L_seg + lambda1 * L_nc + lambda2 * L_ds            (lambda1 = 1, lambda2 = 0.05 in the paper)

* ``L_seg``: cross entropy over the 4 classes + soft Dice over the 3 parts (MONAI ``DiceCELoss``).
* ``L_ds``: per partition head of the image graph G (and of G' too with ``ds_kinematics``; the
  paper writes ``L_ds(F_I, y)``), binary CE + Dice between the head's logits (bilinearly
  upsampled to the label size) and the binary mask of its own part.
* Beyond the paper, with ``image_fallback`` the mixture's L_seg is joined by each branch's own, weighted
  :data:`FALLBACK_BRANCH_WEIGHT` (:mod:`tipseg.models.fallback`).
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

  Beyond the paper, ``nc_negatives = "frames"`` (:class:`FrameContrast`): the candidates of anchor v of
  frame b are its own frame's nodes u (the paper's) and node v of other frames, those of the batch and a
  memory of past training frames, so the loss asks each node to say *which* pose it saw, which fixed
  per-part slots cannot do. Why not ``batch``: measured on the 20-epoch benchmark runs
  (docs/results/cv-small), its term stays at 0.7-0.9 (twice L_seg) and L_seg ends 0.37-0.45 against
  0.32-0.37 without it: the instance discrimination of raw dot products, on the very node states whose
  sigmoid gates the features, competes with segmentation. So ``frames`` contrasts a projection
  g(h) (a training-only MLP, SimCLR's head, dropped from the inference checkpoint) by cosine similarity,
  and leaves out near-duplicate frames (R's part v overlapping the anchor's by IoU > ``nc_duplicate_iou``;
  two frames where part v is absent from R count as duplicates), which no image could tell apart.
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


def part_grids(render: torch.Tensor, grid: tuple[int, int] = (16, 20)) -> torch.Tensor:
    """(B, H, W) labels -> (B, 3, gh * gw) bool: where each part covers at least half a cell of a coarse grid."""
    one_hot = F.one_hot(render, NUM_PARTS + 1)[..., 1:].permute(0, 3, 1, 2).float()
    return (F.adaptive_avg_pool2d(one_hot, grid) >= 0.5).flatten(2)


def grid_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of every pair of (N, 3, G) and (M, 3, G) bool grids, per part: (3, N, M); two empty grids give 1."""
    a, b = a.float().transpose(0, 1), b.float().transpose(0, 1)  # (3, N, G), (3, M, G)
    inter = a @ b.transpose(1, 2)
    union = a.sum(-1)[:, :, None] + b.sum(-1)[:, None, :] - inter
    return torch.where(union > 0, inter / union.clamp_min(1.0), torch.ones_like(union))


class FrameContrast(nn.Module):
    """Equation 3 with negatives from other frames (``nc_negatives = "frames"``; module docstring).

    For anchor z_v(b) = g(h_v(b)) / |.| of G and the projections z' of G' (and symmetrically)::

        l = -log( exp(z_v . z'_v / tau) / sum_{c in C_v(b)} exp(z_v . c / tau) )
        C_v(b) = {z'_u(b) : u in V}  U  {z'_v(f) : f another frame of the batch or the memory, not a duplicate of b}

    The memory holds the (detached) projections and part grids of the last ``nc_memory`` training frames as
    buffers, so a resumed run carries it on. ``forward(h_img, h_kin, render, present)`` returns the mean
    over the kept anchors and, in training mode, pushes the batch into the memory.
    """

    def __init__(self, node_dim: int, tau: float, memory: int = 64, duplicate_iou: float = 0.5,
                 grid: tuple[int, int] = (16, 20)):
        super().__init__()
        self.tau, self.duplicate_iou, self.grid = tau, duplicate_iou, grid
        self.project_img = nn.Sequential(nn.Linear(node_dim, node_dim), nn.ReLU(), nn.Linear(node_dim, node_dim))
        self.project_kin = nn.Sequential(nn.Linear(node_dim, node_dim), nn.ReLU(), nn.Linear(node_dim, node_dim))
        self.register_buffer("memory_img", torch.zeros(memory, NUM_PARTS, node_dim))
        self.register_buffer("memory_kin", torch.zeros(memory, NUM_PARTS, node_dim))
        self.register_buffer("memory_grid", torch.zeros(memory, NUM_PARTS, grid[0] * grid[1], dtype=torch.bool))
        self.register_buffer("memory_filled", torch.zeros(memory, dtype=torch.bool))
        self.register_buffer("memory_next", torch.zeros((), dtype=torch.long))

    def _one_way(self, anchors, own, others, allowed):
        """anchors, own (B, V, D); others (N, V, D) other-frame candidates; allowed (V, B, N) bool."""
        b, v, _ = anchors.shape
        own_sim = torch.bmm(anchors, own.transpose(1, 2))  # (B, V, V): the paper's candidates
        cross = torch.einsum("bvd,nvd->vbn", anchors, others).masked_fill(~allowed, float("-inf"))
        logits = torch.cat([own_sim, cross.permute(1, 0, 2)], dim=2) / self.tau  # (B, V, V + N)
        target = torch.arange(v, device=anchors.device).repeat(b)
        return F.cross_entropy(logits.reshape(b * v, -1), target, reduction="none").reshape(b, v)

    def forward(self, h_img: torch.Tensor, h_kin: torch.Tensor, render: torch.Tensor,
                present: torch.Tensor) -> torch.Tensor:
        z_img = F.normalize(self.project_img(h_img), dim=-1)
        z_kin = F.normalize(self.project_kin(h_kin), dim=-1)
        grids = part_grids(render, self.grid)
        b = z_img.shape[0]
        filled = self.memory_filled
        other_img = torch.cat([z_img, self.memory_img[filled].to(z_img.dtype)])
        other_kin = torch.cat([z_kin, self.memory_kin[filled].to(z_kin.dtype)])
        other_grid = torch.cat([grids, self.memory_grid[filled]])
        allowed = grid_iou(grids, other_grid) <= self.duplicate_iou  # (V, B, N)
        allowed[:, torch.arange(b), torch.arange(b)] = False  # a frame's own node is its positive, not a negative
        per_anchor = torch.cat([self._one_way(z_img, z_kin, other_kin, allowed),
                                self._one_way(z_kin, z_img, other_img, allowed)], dim=1)  # (B, 2V)
        if self.training:
            self._remember(z_img.detach(), z_kin.detach(), grids)
        keep = present.to(per_anchor.dtype).repeat(1, 2)
        return (per_anchor * keep).sum() / keep.sum().clamp_min(1.0)

    @torch.no_grad()
    def _remember(self, z_img, z_kin, grids) -> None:
        size = self.memory_img.shape[0]
        if size == 0:
            return
        slots = (self.memory_next + torch.arange(z_img.shape[0], device=z_img.device)) % size
        self.memory_img[slots] = z_img.to(self.memory_img.dtype)
        self.memory_kin[slots] = z_kin.to(self.memory_kin.dtype)
        self.memory_grid[slots] = grids
        self.memory_filled[slots] = True
        self.memory_next.copy_((self.memory_next + z_img.shape[0]) % size)


class LossTerms(NamedTuple):
    total: torch.Tensor
    seg: torch.Tensor
    nc: torch.Tensor
    ds: torch.Tensor


#: The weight of the stride-4 part head's deep supervision (``trust_stride`` 4): ten times the paper's
#: lambda_ds, since the trust reads its masks directly rather than as a regulariser.
FINE_DS_WEIGHT = 0.5

#: The weight of each branch's own segmentation loss (``image_fallback``), beside the mixture's L_seg: enough that
#: both stay complete answers for the selector to choose between (:mod:`tipseg.models.fallback`).
FALLBACK_BRANCH_WEIGHT = 0.5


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
        self.lambda_trust = cfg.trust_supervision
        self.frame_contrast = (
            FrameContrast(cfg.embed_dim // NUM_PARTS, cfg.tau, cfg.nc_memory, cfg.nc_duplicate_iou)
            if cfg.nc_negatives == "frames" and self.lambda_nc > 0 else None)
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

    @staticmethod
    def trust_loss(trust: torch.Tensor, render: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Binary CE between the trust t_v (B, 3) and how right R's part v is, d_v = 2 |R_v & Y_v| / (|R_v| + |Y_v|),
        averaged over the (sample, part) pairs whose R has part v (elsewhere R gives the decoder nothing to trust).

            L_trust = mean_{R_v != 0} -[d_v log t_v + (1 - d_v) log(1 - t_v)]
        """
        r = F.one_hot(render, NUM_PARTS + 1)[..., 1:].flatten(1, 2).to(trust.dtype)  # (B, HW, 3)
        y = F.one_hot(target, NUM_PARTS + 1)[..., 1:].flatten(1, 2).to(trust.dtype)
        r_area = r.sum(1)
        dice = 2 * (r * y).sum(1) / (r_area + y.sum(1)).clamp_min(1.0)
        has = r_area > 0
        if not has.any():
            return trust.new_zeros(())
        bce = F.binary_cross_entropy(trust.clamp(1e-6, 1 - 1e-6), dice, reduction="none")
        return bce[has].mean()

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
            render = render if render is not None else target
            present = part_presence(target, render)
            if self.frame_contrast is not None:
                nc = self.frame_contrast(out.nodes_img, out.nodes_kin, render, present)
            else:
                nc = node_contrastive_loss(out.nodes_img, out.nodes_kin, self.tau, normalize=self.cosine,
                                           present=present, batch_negatives=self.batch_negatives)
        total = seg + self.lambda_nc * nc + self.lambda_ds * ds
        if out.ds_fine is not None:
            total = total + FINE_DS_WEIGHT * self.deep_supervision(out.ds_fine, target)
        if out.logits_img is not None:
            total = total + FALLBACK_BRANCH_WEIGHT * (self.seg_loss(out.logits_kin, target[:, None])
                                                      + self.seg_loss(out.logits_img, target[:, None]))
        if self.lambda_trust > 0 and out.trust is not None and render is not None:
            total = total + self.lambda_trust * self.trust_loss(out.trust, render, target)
        return LossTerms(total, seg, nc, ds)
