"""The part graph (paper equation 1): base -> wrist -> tip, reasoned over with GCN layers.

F (B, C, h, w) is split channel-wise into |V| = 3 partitions F_v (C/3 channels each, in label order
base, wrist, tip). Each is global-average-pooled into a node state and refined by K GCN layers on
the directed chain base -> wrist -> tip with self loops (Kipf & Welling's propagation with
in-degree normalisation, so information flows only down the kinematic chain)::

    h_v^0     = GAP(F_v)                                       v in {base, wrist, tip}
    H^{k+1}   = sigma(D^-1/2 (A + I) D^-1/2 H^k W^k),  k = 0..K-1   (no sigma after the last)
    a         = sigmoid([h_base^K ; h_wrist^K ; h_tip^K])      (C,) channel attention
    F'        = F * a                                         broadcast over h, w

Each attended partition F'_v has a deep-supervision head (a 1x1 conv, one per partition, as a
grouped conv) predicting the binary mask of its own part, which ties node v to part v.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch_geometric.nn import GCNConv

NUM_PARTS = 3
PART_EDGES = ((0, 1), (1, 2))
"""Directed edges (source, target) of the kinematic chain: base -> wrist, wrist -> tip."""


class PartGraphOutput(NamedTuple):
    features: torch.Tensor  # F' (B, C, h, w): F under the node-state channel attention
    nodes: torch.Tensor  # H^K (B, 3, C/3): node states in part order base, wrist, tip
    ds_logits: torch.Tensor  # (B, 3, h, w): per-partition binary mask logits of its own part


def batched_edge_index(edges: torch.Tensor, batch: int, num_nodes: int = NUM_PARTS) -> torch.Tensor:
    """Repeat a (2, E) edge index for ``batch`` disjoint graphs of ``num_nodes`` nodes (PyG batching)."""
    offsets = torch.arange(batch, device=edges.device) * num_nodes
    return (edges[:, None, :] + offsets[None, :, None]).reshape(2, -1)


class PartGraph(nn.Module):
    """Equation 1 on feature map ``F`` with ``num_layers`` GCN layers of width C/3."""

    def __init__(self, channels: int, num_layers: int = 3):
        super().__init__()
        if channels % NUM_PARTS:
            raise ValueError(f"channels {channels} must divide by {NUM_PARTS}")
        self.node_dim = channels // NUM_PARTS
        # GCNConv adds the self loops and normalises by in-degree (flow source_to_target).
        self.convs = nn.ModuleList(GCNConv(self.node_dim, self.node_dim) for _ in range(num_layers))
        self.act = nn.ReLU()
        self.register_buffer("edge_index", torch.tensor(PART_EDGES, dtype=torch.long).t().contiguous(), persistent=False)
        self.ds_head = nn.Conv2d(channels, NUM_PARTS, kernel_size=1, groups=NUM_PARTS)

    def forward(self, f: torch.Tensor) -> PartGraphOutput:
        b, c = f.shape[:2]
        nodes = f.mean(dim=(2, 3)).reshape(b * NUM_PARTS, self.node_dim)  # partition v = channels [vD, (v+1)D)
        edge_index = batched_edge_index(self.edge_index, b)
        for k, conv in enumerate(self.convs):
            nodes = conv(nodes, edge_index)
            if k < len(self.convs) - 1:
                nodes = self.act(nodes)
        attention = torch.sigmoid(nodes).reshape(b, c, 1, 1)
        attended = f * attention
        return PartGraphOutput(attended, nodes.reshape(b, NUM_PARTS, self.node_dim), self.ds_head(attended))
