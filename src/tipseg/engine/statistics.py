"""Paired statistics of the cross-validation results: bootstrap CIs of our margin over each other label.

Input: per-image result rows (dicts), one per (run, test frame), with keys ``method``, ``label``,
``seed``, ``fold``, ``frame_id`` and the scores (``tip_dice``, ``tip_iou``, ... in [0, 1]).

* **Pairing** (:func:`pair_rows`). Two labels are compared on the same test frames. When both have
  the same set of seeds, pair ``i`` is one (seed, fold, frame_id) and ``d_i = a_i - b_i``. Otherwise
  (one label has several seeds and the other one, or the seeds differ) each label's score is first
  averaged over its seeds per (fold, frame_id)::

      a_f = (1 / |S_a(f)|) sum_{s in S_a(f)} a_{s,f}          (S_a(f): the seeds of a that scored f)

  and pair ``i`` is one (fold, frame_id). Keys present for one label only are left out (and counted).

* **Percentile bootstrap over images** (:func:`paired_bootstrap`). With ``d_i = ours_i - theirs_i``,
  ``i = 1..n``::

      mean difference  D = (1/n) sum_i d_i
      bootstrap mean   D*_b = (1/n) sum_i d_{J_bi},  J_bi ~ Uniform{1..n} i.i.d.,  b = 1..B
      CI (level c)     [ q_{(1-c)/2}(D*), q_{(1+c)/2}(D*) ]          (percentiles of the B means)
      share positive   (1/B) #{b : D*_b > 0}

  Images are the resampling unit, and they are *not* independent: the frames of one procedure are
  correlated (same patient, instruments, light), so this CI is optimistic (too narrow) for
  generalisation to new procedures. A cluster bootstrap over procedures would be honest but is
  meaningless with a handful of folds; hence :func:`compare` also gives the per-fold view, where a
  margin that holds in every held-out procedure says more than a narrow pooled CI.

* **Over procedures** (:func:`fold_level`; the headline interval, issue 20's "statistics that hold"). With ``D_f`` the
  mean paired difference on the images of held-out procedure ``f``, ``f = 1..k``::

      t interval        mean_f D_f  +-  t_{(1+c)/2, k-1} s_D / sqrt(k)          (s_D: sample std, ddof 1)
      procedure bootstrap   percentiles of (1/k) sum_j D_{F_bj},  F_bj ~ Uniform{1..k}

  Both treat each procedure as one observation, which is what generalising to a new procedure asks; with five
  folds they are wide, and the bootstrap's is too narrow for so few (it cannot see beyond the five D_f). Neither
  includes training noise beyond what the folds' own trainings carry; set them beside the seed spread.

* **Seed noise** (:func:`seed_spread`): per label with >= 2 seeds, the mean per seed
  ``m_s = mean over the seed's test images`` and the spread ``max_s m_s - min_s m_s``, to be set next
  to the margins: a margin smaller than the seed spread is within training noise.

All scores here are in the rows' units ([0, 1]); the report scales them to percent.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from tipseg.models.registry import ABLATION_LADDER, METHODS

#: the display order of the methods (our method first): the registry's order
METHOD_ORDER = tuple(METHODS)
#: bootstrap index draws held in memory at once (resamples x images)
_CHUNK = 2_000_000

Row = Mapping[str, Any]


class Pairs(NamedTuple):
    """Aligned paired scores of two labels (see :func:`pair_rows`); pairs sorted by (fold, frame, seed)."""

    a: np.ndarray
    b: np.ndarray
    folds: np.ndarray
    frame_ids: np.ndarray
    seeds: np.ndarray | None  # per pair, None when the scores are seed means
    seed_mean: bool  # True: paired on (fold, frame_id) after averaging over seeds
    unpaired_a: int  # keys of label a with no partner in label b
    unpaired_b: int


def paired_bootstrap(ours: Sequence[float] | np.ndarray, theirs: Sequence[float] | np.ndarray,
                     n_boot: int = 10000, seed: int = 0, ci: float = 0.95) -> dict[str, float | int]:
    """Percentile bootstrap over images of the mean paired difference ``ours - theirs``.

    ``ours[i]`` and ``theirs[i]`` are the scores of the same image. Resamples images with replacement
    (``numpy.random.default_rng(seed)``), see the module docstring for the formulas and why the CI is
    optimistic. Returns ``n``, ``n_boot``, ``ci`` (the level), ``mean_ours``, ``mean_theirs``,
    ``mean_diff``, ``ci_low``, ``ci_high``, ``boot_std`` (std of the bootstrap means) and
    ``share_positive`` (the share of bootstrap means > 0).
    """
    a = np.asarray(ours, dtype=np.float64).ravel()
    b = np.asarray(theirs, dtype=np.float64).ravel()
    if len(a) != len(b):
        raise ValueError(f"paired scores must have equal lengths; got {len(a)} and {len(b)}")
    if len(a) == 0:
        raise ValueError("paired_bootstrap needs at least one pair")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("paired scores must be finite")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1; got {n_boot}")
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1); got {ci}")
    d = a - b
    n = len(d)
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    step = max(1, _CHUNK // n)
    for start in range(0, n_boot, step):
        stop = min(start + step, n_boot)
        means[start:stop] = d[rng.integers(0, n, size=(stop - start, n))].mean(axis=1)
    low, high = np.quantile(means, [(1 - ci) / 2, (1 + ci) / 2])
    return {
        "n": n,
        "n_boot": n_boot,
        "ci": ci,
        "mean_ours": float(a.mean()),
        "mean_theirs": float(b.mean()),
        "mean_diff": float(d.mean()),
        "ci_low": float(low),
        "ci_high": float(high),
        "boot_std": float(means.std()),
        "share_positive": float((means > 0).mean()),
    }


def t_interval_over(values: Sequence[float] | np.ndarray, ci: float = 0.95) -> tuple[float, float | None, float | None]:
    """``(mean, low, high)``: the t interval of the mean of ``values`` (df = k - 1; None bounds for k = 1)."""
    from scipy import stats

    v = np.asarray(values, dtype=np.float64)
    if len(v) == 0:
        raise ValueError("a t interval needs at least one value")
    if len(v) == 1:
        return float(v[0]), None, None
    half = float(stats.t.ppf((1 + ci) / 2, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
    return float(v.mean()), float(v.mean()) - half, float(v.mean()) + half


def fold_level(p: Pairs, n_boot: int = 10000, seed: int = 0, ci: float = 0.95) -> dict[str, Any]:
    """The module docstring's over-procedures statistics of paired scores ``p``: ``folds`` (k), ``fold_diffs``
    (``{fold: D_f}``), ``fold_mean_diff``, ``fold_t_low`` / ``fold_t_high`` (df = k - 1), ``proc_boot_low`` /
    ``proc_boot_high`` (the procedure bootstrap) and ``folds_ahead`` (how many D_f > 0)."""
    folds = sorted(set(p.folds))
    diffs = {f: float((p.a[p.folds == f] - p.b[p.folds == f]).mean()) for f in folds}
    d = np.array(list(diffs.values()))
    mean, low, high = t_interval_over(d, ci)
    boot = paired_bootstrap(d, np.zeros(len(d)), n_boot=n_boot, seed=seed, ci=ci) if len(d) > 1 else None
    return {"folds": len(d), "fold_diffs": diffs, "fold_mean_diff": mean, "fold_t_low": low, "fold_t_high": high,
            "fold_df": len(d) - 1, "proc_boot_low": boot and boot["ci_low"], "proc_boot_high": boot and boot["ci_high"],
            "folds_ahead": int((d > 0).sum())}


def label_method(rows: Iterable[Row], label: str, info: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """The method of a label: from its rows (which must agree), else from ``info``, else the label."""
    methods = {r["method"] for r in rows if r["label"] == label}
    if len(methods) > 1:
        raise ValueError(f"label {label!r} has rows of several methods: {sorted(methods)}")
    if methods:
        return methods.pop()
    if info and label in info and "method" in info[label]:
        return str(info[label]["method"])
    return label


def label_sort_key(label: str, method: str, ours: str = "vkgl") -> tuple:
    """Display order: ``ours`` first, then the baselines by :data:`METHOD_ORDER`, then the ablations
    by :data:`ABLATION_LADDER`, then any other label of our method, alphabetically within groups."""
    group = 0 if label == ours else (1 if method != "vkgl" else 2)
    m = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    rung = ABLATION_LADDER.index(label) if label in ABLATION_LADDER else len(ABLATION_LADDER)
    return group, m, label != method, rung, label


def ordered_labels(rows: Iterable[Row], ours: str = "vkgl") -> list[str]:
    """The labels present in ``rows`` in display order (:func:`label_sort_key`)."""
    methods: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        methods[r["label"]].add(r["method"])
    for label, m in methods.items():
        if len(m) > 1:
            raise ValueError(f"label {label!r} has rows of several methods: {sorted(m)}")
    return sorted(methods, key=lambda lab: label_sort_key(lab, next(iter(methods[lab])), ours))


def _scores_by_key(rows: Iterable[Row], label: str, metric: str) -> dict[tuple, float]:
    """``{(seed, fold, frame_id): score}`` of one label; duplicate keys are an error."""
    out: dict[tuple, float] = {}
    for r in rows:
        if r["label"] != label:
            continue
        key = (int(r["seed"]), str(r["fold"]), str(r["frame_id"]))
        if key in out:
            raise ValueError(f"duplicate row for label {label!r}: seed, fold, frame_id = {key}")
        out[key] = float(r[metric])
    return out


def _seed_averaged(scores: Mapping[tuple, float]) -> dict[tuple, float]:
    """``{(fold, frame_id): mean over the seeds that scored it}``."""
    acc: dict[tuple, list[float]] = defaultdict(list)
    for (_, fold, frame), v in scores.items():
        acc[(fold, frame)].append(v)
    return {k: float(np.mean(v)) for k, v in acc.items()}


def pair_rows(rows: Sequence[Row], label_a: str, label_b: str, metric: str = "tip_dice") -> Pairs:
    """Paired ``metric`` scores of two labels on their common test frames (see the module docstring).

    Same seed sets: pairs are (seed, fold, frame_id). Otherwise each label is averaged over its seeds
    per (fold, frame_id) first (``seed_mean`` True). Pairs are sorted by (fold, frame_id, seed), so the
    result does not depend on the order of ``rows``. Returns a :class:`Pairs` (``a, b, folds, ...``).
    """
    sa, sb = _scores_by_key(rows, label_a, metric), _scores_by_key(rows, label_b, metric)
    seeds_a, seeds_b = {k[0] for k in sa}, {k[0] for k in sb}
    seed_mean = seeds_a != seeds_b
    if seed_mean:
        ka, kb = _seed_averaged(sa), _seed_averaged(sb)
        keys = sorted(ka.keys() & kb.keys())
        folds = [k[0] for k in keys]
        frames = [k[1] for k in keys]
        seeds = None
    else:
        ka, kb = sa, sb
        keys = sorted(ka.keys() & kb.keys(), key=lambda k: (k[1], k[2], k[0]))
        folds = [k[1] for k in keys]
        frames = [k[2] for k in keys]
        seeds = np.array([k[0] for k in keys], dtype=np.int64)
    return Pairs(
        a=np.array([ka[k] for k in keys], dtype=np.float64),
        b=np.array([kb[k] for k in keys], dtype=np.float64),
        folds=np.array(folds, dtype=object),
        frame_ids=np.array(frames, dtype=object),
        seeds=seeds,
        seed_mean=seed_mean,
        unpaired_a=len(ka) - len(keys),
        unpaired_b=len(kb) - len(keys),
    )


def compare(rows: Sequence[Row], ours: str = "vkgl", metric: str = "tip_dice", n_boot: int = 10000,
            seed: int = 0, ci: float = 0.95) -> list[dict[str, Any]]:
    """``ours`` against every other label: a :func:`paired_bootstrap` per fold and pooled (fold "all").

    One dict per (other label, fold), labels in display order, folds sorted, "all" last: the bootstrap
    result (``mean_ours``, ``mean_theirs``, ``mean_diff``, ``ci_low``, ``ci_high``, ``share_positive``,
    ...; the "all" row also the over-procedures statistics of :func:`fold_level`) plus ``ours``, ``theirs`` (the labels), ``metric``, ``fold``, ``pairing`` ("seed" or
    "seed_mean") and the label-level ``unpaired_ours`` / ``unpaired_theirs`` counts. The pooled means
    are over the paired images (not the mean of per-fold means). A label sharing no frame with ours
    gets one "all" row with ``n = 0`` and None statistics. Every bootstrap uses the same ``seed``.
    """
    out: list[dict[str, Any]] = []
    if not any(r["label"] == ours for r in rows):
        return out
    for other in ordered_labels(rows, ours):
        if other == ours:
            continue
        p = pair_rows(rows, ours, other, metric)
        head = {"ours": ours, "theirs": other, "metric": metric}
        tail = {"pairing": "seed_mean" if p.seed_mean else "seed",
                "unpaired_ours": p.unpaired_a, "unpaired_theirs": p.unpaired_b}
        if len(p.a) == 0:
            empty = dict.fromkeys(("mean_ours", "mean_theirs", "mean_diff", "ci_low", "ci_high",
                                   "boot_std", "share_positive"))
            out.append({**head, "fold": "all", "n": 0, "n_boot": n_boot, "ci": ci, **empty, **tail})
            continue
        for fold in [*sorted(set(p.folds)), "all"]:
            keep = np.ones(len(p.a), bool) if fold == "all" else p.folds == fold
            res = paired_bootstrap(p.a[keep], p.b[keep], n_boot=n_boot, seed=seed, ci=ci)
            if fold == "all":
                res |= fold_level(p, n_boot, seed, ci)
            out.append({**head, "fold": fold, **res, **tail})
    return out


def seed_means(rows: Iterable[Row], label: str, metric: str = "tip_dice") -> dict[int, float]:
    """``{seed: mean of metric over that seed's test images}`` of one label (all folds pooled)."""
    acc: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        if r["label"] == label:
            acc[int(r["seed"])].append(float(r[metric]))
    return {s: float(np.mean(v)) for s, v in sorted(acc.items())}


def seed_spread(rows: Sequence[Row], metric: str = "tip_dice") -> list[dict[str, Any]]:
    """Per label with >= 2 seeds: the mean per seed and its spread (module docstring).

    One dict per label (display order): ``label``, ``metric``, ``n_seeds``, ``per_seed``
    (``{seed: m_s}``), ``images_per_seed`` (``{seed: count}``; unequal counts mean the seeds were
    scored on different frames), ``mean`` (of the m_s), ``std`` (sample std of the m_s, ddof = 1) and
    ``spread`` (``max m_s - min m_s``).
    """
    out = []
    for label in ordered_labels(rows):
        per_seed = seed_means(rows, label, metric)
        if len(per_seed) < 2:
            continue
        counts: dict[int, int] = defaultdict(int)
        for r in rows:
            if r["label"] == label:
                counts[int(r["seed"])] += 1
        m = np.array(list(per_seed.values()))
        out.append({
            "label": label,
            "metric": metric,
            "n_seeds": len(per_seed),
            "per_seed": per_seed,
            "images_per_seed": dict(sorted(counts.items())),
            "mean": float(m.mean()),
            "std": float(m.std(ddof=1)),
            "spread": float(m.max() - m.min()),
        })
    return out
