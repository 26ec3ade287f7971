"""The image-only fallback (``image_fallback``, beyond the paper): a trust that decides, per pixel, between the
output guided by R and the network's own image branch.

The skips' trust (:mod:`tipseg.models.render_gate`) only scales R inside the decoder, and measured on trained
networks the decoder does not use its variation (docs/model.md, decision rule 14): fixing it at its mean costs
nothing. Here the choice is made at the output, between two complete answers. VKGL's image branch is the image
encoder and the image graph alone, so a second decoder on its features is a segmentation that R never touched::

    L_kin = Head(Decoder(Z, skips, guide))               the network's R-guided logits (as without the fallback)
    L_img = Head_img(Decoder_img(F', skips))             F': the image graph's gated features, before the fusion
    s     = sigmoid(Select([softmax(L_kin) ; softmax(L_img) ; onehot(R)]))      (B, 1, H, W), inputs detached
    P     = s softmax(L_kin) + (1 - s) softmax(L_img)
    logits = log P                                       (a softmax of the logits gives back P)

Both branches are trained on their own too (:data:`tipseg.losses.FALLBACK_BRANCH_WEIGHT`), so each stays a
complete answer; ``Select`` learns from the mixture's loss only, which of the two to believe where they differ.
With ``kin_augment`` (and ``kin_corrected``) training R is drawn with kinematics errors (and corrected), so there are
frames in which each branch is the right one; without them the selector only ever sees the logged R. Written by
hand: a gated mixture of two softmax outputs is two lines, and no segmentation library has one fed by a rendered
prior.
"""

from __future__ import annotations

from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn


class OutputSelect(nn.Module):
    """``select(logits_kin, logits_img, one_hot) -> s`` (B, 1, H, W) in (0, 1): the R-guided branch's weight.

    Two 3x3 convolutions at full resolution on the two branches' class probabilities and R's one-hot (all
    detached: the selector chooses, it does not reshape the branches). Starts at s = 0.5 everywhere.

    ``adapts_at_test_time``: whether the test-time BN update (and TENT) re-estimates the selector's BatchNorm
    too (:func:`tipseg.engine.test_time.batchnorm_layers`). Its input is how far the two answers and R disagree;
    re-normalising that on a test procedure whose R is worse could remove the very shift it should react to
    (decision rule 20 measures it)."""

    adapts_at_test_time: ClassVar[bool] = True

    def __init__(self, num_classes: int, width: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3 * num_classes, width, 3, padding=1, bias=False), nn.BatchNorm2d(width),
                                 nn.ReLU(inplace=True), nn.Conv2d(width, 1, 3, padding=1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, logits_kin: torch.Tensor, logits_img: torch.Tensor, one_hot: torch.Tensor) -> torch.Tensor:
        x = torch.cat([logits_kin.softmax(1), logits_img.softmax(1), one_hot], dim=1).detach()
        return torch.sigmoid(self.net(x))


def mix_logits(logits_kin: torch.Tensor, logits_img: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``log(s softmax(L_kin) + (1 - s) softmax(L_img))``, computed in log space (logsumexp), so it stays finite
    where one branch is certain."""
    s = s.clamp(1e-6, 1 - 1e-6)
    # logsumexp of a stack rather than torch.logaddexp, which the ONNX exporter (opset 17) cannot translate
    both = torch.stack([torch.log(s) + F.log_softmax(logits_kin, 1), torch.log1p(-s) + F.log_softmax(logits_img, 1)])
    return torch.logsumexp(both, dim=0)
