"""Training and evaluation machinery: test-time BatchNorm adaptation (and, later, the trainer)."""

from __future__ import annotations

from tipseg.engine.test_time import adapt, adapt_bn_statistics, batchnorm_layers, entropy, tent_adapt

__all__ = ["adapt", "adapt_bn_statistics", "batchnorm_layers", "entropy", "tent_adapt"]
