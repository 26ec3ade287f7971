"""Paired bootstrap, pairing of result rows across seeds, per-fold comparisons and seed spread."""

from __future__ import annotations

import random

import numpy as np
import pytest

from tipseg.engine.statistics import compare, ordered_labels, pair_rows, paired_bootstrap, seed_spread


def _row(label, seed, fold, frame, tip, method=None, **extra):
    return {"method": method or label.split("[")[0], "label": label, "seed": seed, "fold": fold,
            "frame_id": frame, "tip_dice": tip, "tip_iou": tip / 2, "tip_empty": False, "wrist_dice": tip,
            "base_dice": tip, "instrument_dice": tip, **extra}


def test_a_known_large_difference_gives_a_ci_containing_it_and_excluding_zero():
    rng = np.random.default_rng(1)
    theirs = rng.uniform(0.3, 0.7, 200)
    ours = theirs + 0.2 + rng.normal(0, 0.02, 200)
    res = paired_bootstrap(ours, theirs, n_boot=2000, seed=0)
    assert res["n"] == 200 and res["n_boot"] == 2000 and res["ci"] == 0.95
    assert res["mean_diff"] == pytest.approx(float(np.mean(ours - theirs)))
    assert res["mean_ours"] == pytest.approx(ours.mean()) and res["mean_theirs"] == pytest.approx(theirs.mean())
    assert res["ci_low"] < 0.2 < res["ci_high"]
    assert res["ci_low"] > 0 and res["share_positive"] == 1.0
    assert res["ci_high"] - res["ci_low"] < 0.01  # noise sd 0.02 / sqrt(200) ~ 0.0014


def test_a_small_difference_against_large_noise_gives_a_ci_containing_zero():
    rng = np.random.default_rng(2)
    theirs = rng.uniform(0.2, 0.8, 40)
    ours = np.clip(theirs + 0.01 + rng.normal(0, 0.3, 40), 0, 1)
    res = paired_bootstrap(ours, theirs, n_boot=2000, seed=0)
    assert res["ci_low"] < 0 < res["ci_high"]
    assert 0.05 < res["share_positive"] < 0.95


def test_identical_inputs_give_a_zero_ci():
    x = np.linspace(0, 1, 17)
    res = paired_bootstrap(x, x.copy(), n_boot=500)
    assert (res["mean_diff"], res["ci_low"], res["ci_high"], res["share_positive"]) == (0.0, 0.0, 0.0, 0.0)


def test_percentile_ci_on_two_images_by_hand():
    # d = (0, 1): a resampled mean is 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4.
    res = paired_bootstrap([1.0, 1.0], [1.0, 0.0], n_boot=20000, seed=3)
    assert res["mean_diff"] == 0.5
    assert (res["ci_low"], res["ci_high"]) == (0.0, 1.0)
    assert res["share_positive"] == pytest.approx(0.75, abs=0.01)
    assert res["boot_std"] == pytest.approx(np.sqrt(0.125), abs=0.01)
    one = paired_bootstrap([0.7], [0.4], n_boot=100)
    assert one["ci_low"] == pytest.approx(0.3) and one["ci_high"] == pytest.approx(0.3)


def test_bootstrap_is_deterministic_under_a_seed():
    rng = np.random.default_rng(4)
    a, b = rng.uniform(size=300), rng.uniform(size=300)
    assert paired_bootstrap(a, b, n_boot=3000, seed=7) == paired_bootstrap(a, b, n_boot=3000, seed=7)
    assert paired_bootstrap(a, b, n_boot=3000, seed=7) != paired_bootstrap(a, b, n_boot=3000, seed=8)
    # many images: the index draws come in chunks; still deterministic and sensible
    big_a, big_b = rng.uniform(size=5000), rng.uniform(size=5000)
    r1, r2 = (paired_bootstrap(big_a, big_b, n_boot=1000, seed=1) for _ in range(2))
    assert r1 == r2 and r1["ci_low"] < r1["mean_diff"] < r1["ci_high"]


@pytest.mark.parametrize("a, b", [([0.1, 0.2], [0.1]), ([], [])])
def test_bootstrap_rejects_unequal_lengths_and_empty_input(a, b):
    with pytest.raises(ValueError):
        paired_bootstrap(a, b)


def test_bootstrap_rejects_nan_and_bad_levels():
    with pytest.raises(ValueError, match="finite"):
        paired_bootstrap([0.1, float("nan")], [0.1, 0.2])
    with pytest.raises(ValueError, match="ci"):
        paired_bootstrap([0.1], [0.2], ci=95)


def test_pairing_with_the_same_seeds_pairs_seed_by_seed():
    rows = [_row("vkgl", s, f, fr, 0.5 + 0.1 * s) for s in (0, 1) for f in ("p1", "p2") for fr in ("a", "b")]
    rows += [_row("unet", s, f, fr, 0.4) for s in (0, 1) for f in ("p1", "p2") for fr in ("a", "b")]
    p = pair_rows(rows, "vkgl", "unet")
    assert not p.seed_mean and len(p.a) == 8
    assert list(p.folds) == ["p1"] * 4 + ["p2"] * 4
    assert list(p.frame_ids[:4]) == ["a", "a", "b", "b"] and list(p.seeds[:2]) == [0, 1]
    assert np.allclose(p.a[:2], [0.5, 0.6]) and np.allclose(p.b, 0.4)
    shuffled = rows[:]
    random.Random(0).shuffle(shuffled)
    q = pair_rows(shuffled, "vkgl", "unet")
    assert np.array_equal(p.a, q.a) and np.array_equal(p.b, q.b) and list(p.folds) == list(q.folds)


def test_pairing_across_different_seeds_averages_each_label_over_its_seeds():
    rows = [_row("vkgl", s, "p1", fr, v) for s, vals in ((0, (0.6, 0.2)), (1, (0.8, 0.4)), (2, (0.7, 0.3)))
            for fr, v in zip(("a", "b"), vals)]
    rows += [_row("unet", 5, "p1", "a", 0.5), _row("unet", 5, "p1", "b", 0.1), _row("unet", 5, "p2", "c", 0.9)]
    p = pair_rows(rows, "vkgl", "unet", metric="tip_dice")
    assert p.seed_mean and p.seeds is None
    assert list(p.frame_ids) == ["a", "b"] and np.allclose(p.a, [0.7, 0.3]) and np.allclose(p.b, [0.5, 0.1])
    assert (p.unpaired_a, p.unpaired_b) == (0, 1)  # frame c of p2: unet only
    iou = pair_rows(rows, "vkgl", "unet", metric="tip_iou")
    assert np.allclose(iou.a, [0.35, 0.15])
    # one seed each but different seeds: also averaged (trivially) and paired on (fold, frame)
    single = [_row("vkgl", 0, "p1", "a", 0.6), _row("unet", 1, "p1", "a", 0.5)]
    s = pair_rows(single, "vkgl", "unet")
    assert s.seed_mean and np.allclose(s.a - s.b, [0.1])


def test_pairing_rejects_duplicate_rows():
    rows = [_row("vkgl", 0, "p1", "a", 0.6), _row("vkgl", 0, "p1", "a", 0.7), _row("unet", 0, "p1", "a", 0.5)]
    with pytest.raises(ValueError, match="duplicate"):
        pair_rows(rows, "vkgl", "unet")


def _cv_rows(seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for label, mu, seeds in (("vkgl", 0.8, (0, 1)), ("unet", 0.6, (0,)), ("vkgl[vis]", 0.75, (0, 1))):
        for s in seeds:
            for fold, n in (("p1", 30), ("p2", 20)):
                rows += [_row(label, s, fold, f"{i:03d}", float(np.clip(mu + rng.normal(0, 0.05), 0, 1)))
                         for i in range(n)]
    return rows


def test_compare_gives_per_fold_and_pooled_results_for_every_other_label():
    rows = _cv_rows()
    res = compare(rows, n_boot=500)
    assert [(r["theirs"], r["fold"]) for r in res] == [
        ("unet", "p1"), ("unet", "p2"), ("unet", "all"), ("vkgl[vis]", "p1"), ("vkgl[vis]", "p2"), ("vkgl[vis]", "all")]
    unet_all = res[2]
    assert unet_all["n"] == 50 and unet_all["pairing"] == "seed_mean"
    p = pair_rows(rows, "vkgl", "unet")
    assert unet_all["mean_ours"] == pytest.approx(p.a.mean()) and unet_all["mean_theirs"] == pytest.approx(p.b.mean())
    assert unet_all["ci_low"] > 0.15 and res[0]["n"] == 30 and res[1]["n"] == 20
    vis_all = res[5]
    assert vis_all["pairing"] == "seed" and vis_all["n"] == 100
    assert compare(rows, n_boot=500) == res  # deterministic
    assert compare([r for r in rows if r["label"] != "vkgl"]) == []


def test_compare_reports_a_label_without_common_frames():
    rows = [_row("vkgl", 0, "p1", "a", 0.6), _row("unet", 0, "p2", "b", 0.5)]
    (res,) = compare(rows, n_boot=100)
    assert res["theirs"] == "unet" and res["n"] == 0 and res["mean_diff"] is None and res["fold"] == "all"


def test_seed_spread_by_hand():
    rows = [_row("vkgl", 0, "p1", "a", 0.6), _row("vkgl", 0, "p2", "b", 0.8),  # seed 0: 0.7
            _row("vkgl", 1, "p1", "a", 0.9), _row("vkgl", 1, "p2", "b", 0.9),  # seed 1: 0.9
            _row("vkgl", 2, "p1", "a", 0.8),                                   # seed 2: 0.8 (one image)
            _row("unet", 0, "p1", "a", 0.5)]
    (s,) = seed_spread(rows)
    assert s["label"] == "vkgl" and s["n_seeds"] == 3
    assert s["per_seed"] == pytest.approx({0: 0.7, 1: 0.9, 2: 0.8})
    assert s["spread"] == pytest.approx(0.2) and s["mean"] == pytest.approx(0.8) and s["std"] == pytest.approx(0.1)
    assert s["images_per_seed"] == {0: 2, 1: 2, 2: 1}


def test_labels_are_ordered_ours_then_baselines_then_the_ablation_ladder():
    labels = ["vkgl[full+batchneg]", "colleoni", "vkgl[vis+kin]", "unet", "vkgl", "vkgl[vis]", "swin"]
    rows = [_row(lab, 0, "p", "a", 0.5) for lab in labels]
    assert ordered_labels(rows) == ["vkgl", "unet", "swin", "colleoni", "vkgl[vis]", "vkgl[vis+kin]",
                                    "vkgl[full+batchneg]"]
    with pytest.raises(ValueError, match="several methods"):
        ordered_labels([*rows, _row("unet", 1, "p", "a", 0.5, method="swin")])


def test_over_procedures_the_t_interval_and_the_procedure_bootstrap_treat_each_fold_as_one_observation():
    """Five folds with known mean differences: the pooled row's fold-level figures by hand (scipy's t quantile),
    independent of how many images each fold has."""
    from scipy import stats as st

    from tipseg.engine.statistics import fold_level

    diffs = {"p1": 0.10, "p2": 0.02, "p3": -0.04, "p4": 0.06, "p5": 0.12}
    rows = []
    for k, (fold, d) in enumerate(diffs.items()):
        n = 5 + 20 * k  # unequal image counts: the image mean would weigh p5 most, the fold mean does not
        rows += [_row("vkgl", 0, fold, f"{i}", 0.5 + d) for i in range(n)]
        rows += [_row("unet", 0, fold, f"{i}", 0.5) for i in range(n)]
    (*_, pooled) = compare(rows, n_boot=2000)
    d = np.array(list(diffs.values()))
    half = st.t.ppf(0.975, 4) * d.std(ddof=1) / np.sqrt(5)
    assert pooled["folds"] == 5 and pooled["fold_df"] == 4 and pooled["folds_ahead"] == 4
    assert pooled["fold_mean_diff"] == pytest.approx(d.mean())
    assert pooled["fold_t_low"] == pytest.approx(d.mean() - half) and pooled["fold_t_high"] == pytest.approx(d.mean() + half)
    assert pooled["fold_diffs"] == pytest.approx(diffs)
    assert pooled["mean_diff"] != pytest.approx(d.mean())  # the image mean differs: it weighs the folds by images
    # the procedure bootstrap stays within the folds' range and is narrower than the t interval with five folds
    assert d.min() <= pooled["proc_boot_low"] < d.mean() < pooled["proc_boot_high"] <= d.max()
    assert pooled["fold_t_low"] < pooled["proc_boot_low"]
    one = fold_level(pair_rows([r for r in rows if r["fold"] == "p1"], "vkgl", "unet"))
    assert one["folds"] == 1 and one["fold_t_low"] is None and one["proc_boot_low"] is None


def test_the_statistics_page_compares_every_label_beyond_the_paper_and_leads_with_the_procedure_interval(tmp_path):
    from tipseg.engine.report import write_tables
    from tipseg.engine.report_tables import has_modifiers, statistics_anchors

    assert has_modifiers("vkgl[full+skips]") and has_modifiers("colleoni[kinaug]")
    assert not has_modifiers("vkgl[vis+kin]") and not has_modifiers("unet") and not has_modifiers("vkgl")
    rows = _cv_rows() + [dict(r, label="colleoni[kinaug]", method="colleoni") for r in _cv_rows(3) if r["label"] == "unet"]
    assert statistics_anchors(rows) == ["vkgl", "colleoni[kinaug]"]
    write_tables(rows, None, tmp_path, "test", n_boot=200)
    md = (tmp_path / "statistics.md").read_text()
    assert "vkgl, colleoni[kinaug] against every other label" in md
    header = next(line for line in md.splitlines() if line.startswith("| Ours | Other | Procedures"))
    assert header.index("t CI") < header.index("CI (images)")  # the headline interval comes first
    assert "| vkgl | colleoni[kinaug] | 2 |" in md and "| colleoni[kinaug] | vkgl | 2 |" not in md  # each pair once
    import csv

    with (tmp_path / "statistics.csv").open() as fh:
        assert "fold_diffs" not in next(csv.reader(fh))
