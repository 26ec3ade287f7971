"""Intervals of the benchmarks' means: a percentile bootstrap over images and a t interval over procedures.

The bootstrap is :func:`tipseg.engine.statistics.paired_bootstrap`'s (images resampled with replacement):
the interval of one mean is that of its difference with zero, that of a gap the paired one. The t interval of
a mean over ``k`` procedures is ``mean +- t_{(1+c)/2, k-1} s / sqrt(k)`` (``s`` the sample standard deviation,
ddof 1): the honest interval for a new procedure, where the image bootstrap is optimistic (DESIGN.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tipseg.engine.statistics import paired_bootstrap, t_interval_over

#: bootstrap resamples and seed of every benchmark interval
N_BOOT = 10000
LEVEL = 0.95


def _rounded(x: float | None, digits: int = 4) -> float | None:
    return None if x is None else round(float(x), digits)


def bootstrap_gap(a: Sequence[float], b: Sequence[float], n_boot: int = N_BOOT) -> dict:
    """Mean of ``a - b`` over paired images with its bootstrap interval: ``mean``, ``ci_low``, ``ci_high``, ``n``."""
    r = paired_bootstrap(a, b, n_boot=n_boot, seed=0, ci=LEVEL)
    return {"mean": _rounded(r["mean_diff"]), "ci_low": _rounded(r["ci_low"]), "ci_high": _rounded(r["ci_high"]),
            "n": r["n"]}


def bootstrap_mean(scores: Sequence[float], n_boot: int = N_BOOT) -> dict:
    """Mean of ``scores`` over images with its bootstrap interval: ``mean``, ``ci_low``, ``ci_high``, ``n``."""
    return bootstrap_gap(scores, np.zeros(len(scores)), n_boot)


def t_interval(values: Sequence[float]) -> dict:
    """Mean of per-procedure ``values`` with its t interval (df = k - 1; None bounds for one procedure):
    ``mean``, ``t_low``, ``t_high``, ``n``, ``df``."""
    if len(values) == 0:
        raise ValueError("t_interval needs at least one value")
    mean, low, high = t_interval_over(values, LEVEL)
    return {"mean": _rounded(mean), "t_low": _rounded(low), "t_high": _rounded(high), "n": len(values),
            "df": len(values) - 1}
