"""Test-time adaptation of BatchNorm to the held-out procedure.

A new procedure changes the image statistics (colour, light, texture) while the learned weights
stay valid, so the normalisation statistics are what goes stale. Two options, both leaving every
weight outside BatchNorm untouched:

* ``bn`` (statistics re-estimation, "AdaBN"): reset every BatchNorm's running mean/variance and
  re-estimate them over the test batches as a cumulative average (momentum None), with the model
  otherwise in eval mode and no gradients::

      mu_c = mean over test pixels of x_c,   sigma_c^2 = var over test pixels of x_c

* ``tent`` (Wang et al., ICLR 2021): the same re-estimation, and per batch ``steps`` Adam steps on
  the BatchNorm affine parameters (gamma, beta) only, minimising the mean prediction entropy
  ``H = -sum_c p_c log p_c`` of the softmax over the 4 classes, BN normalising with the batch's
  statistics. After adaptation the model is back in eval mode with the re-estimated statistics.

``batches`` yields ``(image, render)`` tuples or mappings with keys ``image`` and ``render``.
torch has no helper for either (torch.optim.swa_utils.update_bn is close to ``bn`` but puts the
whole model in train mode, which would also switch dropout on), hence the few lines here.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from itertools import islice
from typing import Any

import torch
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from tipseg.config import TestTimeConfig
from tipseg.errors import TipsegError


def batchnorm_layers(model: nn.Module) -> list[_BatchNorm]:
    """The BatchNorm layers that test-time adaptation changes: all but those inside a module whose
    ``adapts_at_test_time`` is False (they keep their training statistics and affine parameters)."""
    kept = {id(b) for m in model.modules() if getattr(m, "adapts_at_test_time", True) is False for b in m.modules()}
    return [m for m in model.modules() if isinstance(m, _BatchNorm) and id(m) not in kept]


def _inputs(batch: Any) -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(batch, Mapping):
        return batch["image"], batch.get("render")
    if isinstance(batch, (tuple, list)) and len(batch) >= 1:
        return batch[0], (batch[1] if len(batch) > 1 else None)
    raise TipsegError(f"test-time batches must be (image, render) or a mapping; got {type(batch).__name__}")


def _logits(output: Any) -> torch.Tensor:
    return output.logits if hasattr(output, "logits") else output


@contextmanager
def _bn_reestimation(model: nn.Module) -> Iterator[list[_BatchNorm]]:
    """Model in eval mode, BN layers in train mode with fresh cumulative-average statistics."""
    layers = batchnorm_layers(model)
    momenta = [bn.momentum for bn in layers]
    model.eval()
    for bn in layers:
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
    try:
        yield layers
    finally:
        for bn, momentum in zip(layers, momenta):
            bn.momentum = momentum
        model.eval()


def adapt_bn_statistics(model: nn.Module, batches: Iterable[Any], max_batches: int | None = None) -> int:
    """Re-estimate every BatchNorm's running statistics on ``batches``; returns the batches used."""
    used = 0
    with _bn_reestimation(model), torch.no_grad():
        for batch in islice(batches, max_batches):
            image, render = _inputs(batch)
            model(image, render)
            used += 1
    if used == 0:
        raise TipsegError("test-time BN adaptation got no test batches")
    return used


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """Mean over pixels of the softmax entropy over the class dimension 1."""
    log_p = torch.log_softmax(logits, dim=1)
    return -(log_p.exp() * log_p).sum(dim=1).mean()


def tent_adapt(
    model: nn.Module, batches: Iterable[Any], steps: int = 1, lr: float = 1e-4, max_batches: int | None = None
) -> list[float]:
    """TENT: entropy minimisation on the BN affine parameters; returns the entropy before each step."""
    grad_state = {name: p.requires_grad for name, p in model.named_parameters()}
    model.requires_grad_(False)
    entropies: list[float] = []
    try:
        with _bn_reestimation(model) as layers:
            params = [p for bn in layers for p in (bn.weight, bn.bias) if p is not None]
            if not params:
                raise TipsegError("TENT needs BatchNorm layers with affine parameters; the model has none")
            for p in params:
                p.requires_grad_(True)
            optimizer = torch.optim.Adam(params, lr=lr)
            for batch in islice(batches, max_batches):
                image, render = _inputs(batch)
                for _ in range(steps):
                    loss = entropy(_logits(model(image, render)))
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    entropies.append(float(loss.detach()))
    finally:
        for name, p in model.named_parameters():
            p.requires_grad_(grad_state[name])
    if not entropies:
        raise TipsegError("test-time TENT adaptation got no test batches")
    return entropies


def adapt(model: nn.Module, batches: Iterable[Any], cfg: TestTimeConfig) -> dict:
    """Apply the test-time adaptation ``cfg.mode`` (none, bn, tent); returns a small summary."""
    if cfg.mode == "none":
        return {"mode": "none"}
    if cfg.mode == "bn":
        return {"mode": "bn", "batches": adapt_bn_statistics(model, batches, cfg.max_batches)}
    entropies = tent_adapt(model, batches, cfg.tent_steps, cfg.tent_lr, cfg.max_batches)
    return {"mode": "tent", "steps": len(entropies), "entropy_first": entropies[0], "entropy_last": entropies[-1]}
