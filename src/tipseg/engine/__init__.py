"""Training and evaluation machinery, one module each.

``module`` (the Lightning module: network, loss, optimiser, schedule), ``train`` (``tipseg train``),
``evaluate`` (``tipseg evaluate``: per-image scores at the label's size, test-time adaptation),
``cross_validation`` (``tipseg cv``: leave-one-procedure-out, resumable), ``metrics`` (Dice / IoU and the
empty-mask convention), ``statistics`` (paired bootstrap, seed spread), ``report`` (tables and figures),
``checkpoint`` (schema-checked, weights-only loading) and ``test_time`` (BN re-estimation, TENT).
"""

from __future__ import annotations

from tipseg.engine.test_time import adapt, adapt_bn_statistics, batchnorm_layers, entropy, tent_adapt

__all__ = ["adapt", "adapt_bn_statistics", "batchnorm_layers", "entropy", "tent_adapt"]
