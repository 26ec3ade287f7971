"""Report layer: table means by hand on a toy 2-fold run, written files, empty cases, figures."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from tipseg.engine.report import (
    boxplot,
    empty_share,
    learning_curves,
    qualitative_grid,
    robustness_plot,
    robustness_table,
    table1,
    table2,
    table3,
    write_tables,
)

MADE_BY = "tipseg cv --runs r1,r2 (test)"


def _row(label, seed, fold, frame, tip, method=None, empty=False):
    return {"method": method or label.split("[")[0], "label": label, "seed": seed, "fold": fold,
            "frame_id": frame, "tip_dice": tip, "tip_iou": tip / 2, "wrist_dice": 0.6, "wrist_iou": 0.4,
            "base_dice": 0.9, "base_iou": 0.8, "instrument_dice": 0.8, "instrument_iou": 0.7, "tip_empty": empty}


def _toy():
    """Fold A: 1 frame, fold B: 3 frames. vkgl seeds 0 and 1, unet seed 0, one ablation."""
    rows = [_row("vkgl", 0, "A", "a0", 1.0, empty=True)]
    rows += [_row("vkgl", 0, "B", f"b{i}", 0.5) for i in range(3)]
    rows += [_row("vkgl", 1, "A", "a0", 0.8)] + [_row("vkgl", 1, "B", f"b{i}", 0.3) for i in range(3)]
    rows += [_row("unet", 0, "A", "a0", 0.6)] + [_row("unet", 0, "B", f"b{i}", 0.2) for i in range(3)]
    rows += [_row("vkgl[vis]", 0, "A", "a0", 0.4)] + [_row("vkgl[vis]", 0, "B", f"b{i}", 0.4) for i in range(3)]
    info = {"vkgl": {"params_m": 12.5, "fps": 31.0, "method": "vkgl"},
            "unet": {"params_m": 7.8, "fps": 60.0, "method": "unet"},
            "vkgl[vis]": {"params_m": 10.0, "fps": 40.0, "method": "vkgl"}}
    return rows, info


def test_table1_pooled_means_by_hand():
    rows, info = _toy()
    t1 = table1(rows, info)
    assert [r["label"] for r in t1] == ["vkgl", "unet"]  # ablations left out
    v, u = t1
    # seed 0: (1.0 + 3 * 0.5) / 4 = 0.625; seed 1: (0.8 + 3 * 0.3) / 4 = 0.425; mean 0.525
    assert v["tip_dice"] == pytest.approx(52.5) and v["tip_iou"] == pytest.approx(26.25)
    assert v["tip_dice_std"] == pytest.approx(100 * np.std([0.625, 0.425], ddof=1))
    assert (v["seeds"], v["folds"], v["images"], v["fps"], v["params_m"]) == (2, 2, 4, 31.0, 12.5)
    assert u["tip_dice"] == pytest.approx(30.0) and u["tip_dice_std"] is None and u["seeds"] == 1
    assert v["wrist_dice"] == pytest.approx(60.0) and v["instrument_dice"] == pytest.approx(80.0)


def test_table2_mean_of_procedures_differs_from_the_pooled_mean():
    rows, _ = _toy()
    t2 = {(r["fold"], r["label"]): r for r in table2(rows)}
    assert t2[("A", "vkgl")]["tip_dice"] == pytest.approx(90.0)  # seeds 1.0 and 0.8
    assert t2[("B", "vkgl")]["tip_dice"] == pytest.approx(40.0)  # seeds 0.5 and 0.3
    assert t2[("mean", "vkgl")]["tip_dice"] == pytest.approx(65.0)  # (90 + 40) / 2
    assert t2[("pooled", "vkgl")]["tip_dice"] == pytest.approx(52.5)  # (90 + 3 * 40) / 4
    assert t2[("mean", "unet")]["tip_dice"] == pytest.approx(40.0) and t2[("pooled", "unet")]["tip_dice"] == 30.0
    assert t2[("mean", "unet")]["tip_iou"] == pytest.approx(20.0)
    assert ("A", "vkgl[vis]") in t2 and t2[("mean", "vkgl")]["folds"] == 2


def test_table3_ladder_order_and_steps():
    rows, info = _toy()
    for label, v in (("vkgl[vis+kin]", 0.45), ("vkgl[full+batchneg]", 0.6), ("vkgl[vis+gcn]", 0.42)):
        rows += [_row(label, 0, f, fr, v) for f, fr in (("A", "a0"), ("B", "b0"), ("B", "b1"), ("B", "b2"))]
    t3 = table3(rows, info)
    assert [r["label"] for r in t3] == ["vkgl[vis]", "vkgl[vis+gcn]", "vkgl[vis+kin]", "vkgl", "vkgl[full+batchneg]"]
    assert [r["vs"] for r in t3] == [None, "vkgl[vis]", "vkgl[vis+gcn]", "vkgl[vis+kin]", "vkgl"]
    assert t3[0]["delta_tip_dice"] is None
    assert t3[1]["delta_tip_dice"] == pytest.approx(2.0) and t3[2]["delta_tip_dice"] == pytest.approx(3.0)
    assert t3[3]["delta_tip_dice"] == pytest.approx(52.5 - 45.0)
    assert t3[4]["delta_tip_dice"] == pytest.approx(60.0 - 52.5) and t3[4]["rung"] == "full+batchneg"
    assert t3[3]["rung"] == "full" and t3[0]["params_m"] == 10.0


def test_table3_compares_every_row_on_the_folds_all_rows_have():
    rows, info = _toy()
    rows += [_row("vkgl[vis+kin]", 0, "B", f"b{i}", 0.45) for i in range(3)]  # fold A not run yet
    t3 = {r["label"]: r for r in table3(rows, info)}
    assert {r["folds"] for r in t3.values()} == {1}
    assert t3["vkgl"]["tip_dice"] == pytest.approx(40.0)  # fold B only: seeds 0.5 and 0.3
    assert t3["vkgl[vis+kin]"]["delta_tip_dice"] == pytest.approx(45.0 - 40.0)  # vs vkgl[vis] on fold B


def test_empty_mask_share():
    rows, _ = _toy()
    shares = {e["label"]: e for e in empty_share(rows)}
    assert shares["vkgl"]["share"] == pytest.approx(1 / 8) and shares["vkgl"]["tip_empty"] == 1
    assert shares["vkgl"]["per_fold"] == {"A": 0.5, "B": 0.0} and shares["unet"]["share"] == 0.0


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _md_first_line(path):
    return path.read_text().splitlines()[0]


def test_write_tables_writes_files_that_parse(tmp_path):
    rows, info = _toy()
    files = write_tables(rows, info, tmp_path / "report", MADE_BY, n_boot=300)
    names = sorted(f.name for f in files)
    assert names == sorted(f"{t}.{e}" for t in ("table1", "table2", "table3", "statistics") for e in ("md", "csv", "json"))
    out = tmp_path / "report"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left
    for name, n_rows in (("table1", 2), ("table2", 3 * (2 + 2)), ("table3", 2)):
        doc = json.loads((out / f"{name}.json").read_text())
        assert doc["made_by"] == MADE_BY and len(doc["rows"]) == n_rows
        table = _csv(out / f"{name}.csv")
        assert len(table) == n_rows and not table[0]["label"].startswith("#")
        assert _md_first_line(out / f"{name}.md") == f"<!-- made by: {MADE_BY} -->"
    t1 = _csv(out / "table1.csv")
    assert float(t1[0]["tip_dice"]) == pytest.approx(52.5) and t1[1]["tip_dice_std"] == ""
    assert "52.5 ± 14.1" in (out / "table1.md").read_text()
    md2 = (out / "table2.md").read_text()
    assert "mean of the per-procedure means" in md2 and "65.0 / 32.5" in md2 and "52.5 / 26.2" in md2
    stats = json.loads((out / "statistics.json").read_text())
    assert stats["made_by"] == MADE_BY and stats["n_boot"] == 300
    comp = {(c["theirs"], c["fold"]): c for c in stats["comparisons"]}
    assert set(comp) == {(lab, f) for lab in ("unet", "vkgl[vis]") for f in ("A", "B", "all")}
    assert comp[("unet", "all")]["mean_diff"] == pytest.approx(22.5)  # 52.5 - 30, seed means paired
    assert comp[("unet", "all")]["seed_spread_ours"] == pytest.approx(20.0)
    assert comp[("unet", "A")]["empty_share_ours"] == 0.5
    assert [s["label"] for s in stats["seed_spread"]] == ["vkgl"]
    assert stats["seed_spread"][0]["per_seed"] == {"0": 62.5, "1": 42.5}
    assert {e["label"] for e in stats["empty_share"]} == {"vkgl", "unet", "vkgl[vis]"}
    assert len(_csv(out / "statistics.csv")) == 6
    md = (out / "statistics.md").read_text()
    assert _md_first_line(out / "statistics.md") == f"<!-- made by: {MADE_BY} -->"
    assert "optimistic" in md and "Per held-out procedure" in md and "Empty tip masks" in md


def test_write_tables_without_ablations_or_runs(tmp_path):
    rows, info = _toy()
    no_ablation = [r for r in rows if r["label"] != "vkgl[vis]"]
    write_tables(no_ablation, info, tmp_path / "a", MADE_BY, n_boot=100)
    assert "No ablation runs yet." in (tmp_path / "a" / "table3.md").read_text()
    assert len(json.loads((tmp_path / "a" / "table3.json").read_text())["rows"]) == 1  # the full model
    only_baselines = [r for r in rows if r["method"] != "vkgl"]
    write_tables(only_baselines, info, tmp_path / "b", MADE_BY, n_boot=100)
    assert "No runs yet." in (tmp_path / "b" / "table3.md").read_text()
    assert "No runs yet." in (tmp_path / "b" / "statistics.md").read_text()
    write_tables([], {}, tmp_path / "c", MADE_BY)
    for name in ("table1", "table2", "table3"):
        assert "No runs yet." in (tmp_path / "c" / f"{name}.md").read_text()
        assert json.loads((tmp_path / "c" / f"{name}.json").read_text())["rows"] == []
        assert (tmp_path / "c" / f"{name}.csv").read_text() == ""


def _png(path, min_w, min_h):
    with Image.open(path) as im:
        assert im.format == "PNG" and im.width >= min_w and im.height >= min_h
        assert im.width <= 4000 and im.height <= 3000
        return im.size, dict(im.info)


def test_boxplot_writes_a_png(tmp_path):
    rows, _ = _toy()
    rng = np.random.default_rng(0)
    rows += [_row(lab, 0, "C", f"c{i}", float(rng.uniform())) for lab in ("vkgl", "unet") for i in range(20)]
    _, info = _png(boxplot(rows, tmp_path / "figs" / "box.png", made_by=MADE_BY), 800, 500)
    assert info["Description"] == MADE_BY
    assert 140 < info["dpi"][0] < 160
    _png(boxplot(rows, tmp_path / "box_all.png", labels=["vkgl", "unet", "vkgl[vis]"], metric="tip_iou"), 800, 500)
    _png(boxplot([], tmp_path / "empty.png"), 500, 300)


def test_learning_curves_write_a_png_from_runs_of_different_lengths(tmp_path):
    def run(n, top):
        return [{"epoch": e, "train_loss": 1.0 / (e + 1), "val_tip_dice": top * e / max(n - 1, 1)} for e in range(n)]

    curves = {"vkgl": [run(20, 0.6), run(40, 0.7)], "unet": [run(20, 0.5)]}
    _, info = _png(learning_curves(curves, tmp_path / "curves.png", made_by=MADE_BY), 1000, 350)
    assert info["Description"] == MADE_BY


def _points():
    pts = [{"label": "vkgl", "scale": s, "tip_dice": 0.8 - 0.03 * s, "tip_dice_ci_low": 0.77 - 0.03 * s,
            "tip_dice_ci_high": 0.83 - 0.03 * s} for s in (0, 0.5, 1, 2, 4)]
    pts += [{"label": "vkgl[vis+kin]", "scale": s, "tip_dice": 0.75 - 0.05 * s} for s in (0, 0.5, 1, 2, 4)]
    return pts + [{"label": "unet", "scale": 1.0, "tip_dice": 0.7, "tip_dice_ci_low": 0.68, "tip_dice_ci_high": 0.72}]


def test_robustness_plot_and_table(tmp_path):
    pts = _points()
    _, info = _png(robustness_plot(pts, tmp_path / "rob.png", flat_labels={"unet"}, made_by=MADE_BY), 600, 400)
    assert info["Description"] == MADE_BY
    md = robustness_table(pts, flat_labels={"unet"}, made_by=MADE_BY)
    lines = md.splitlines()
    assert lines[0] == f"<!-- made by: {MADE_BY} -->"
    assert "| Label | ×0 | ×0.5 | ×1 | ×2 | ×4 |" in lines
    assert "| vkgl | 80.0 [77.0, 83.0] | 78.5 [75.5, 81.5] | 77.0 [74.0, 80.0] | 74.0 [71.0, 77.0] | " \
           "68.0 [65.0, 71.0] |" in lines
    assert "| unet (image only) | " + " | ".join(["70.0 [68.0, 72.0]"] * 5) + " |" in lines
    assert "| vkgl[vis+kin] | 75.0 | 72.5 | 70.0 | 65.0 | 55.0 |" in lines
    with pytest.raises(ValueError, match="percent"):
        robustness_table([{"label": "vkgl", "scale": 0, "tip_dice": 80.0}])
    with pytest.raises(ValueError, match="two robustness points"):
        robustness_plot(pts + pts[:1], tmp_path / "dup.png")


def test_qualitative_grid_writes_a_png(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    labels = rng.integers(0, 4, (120, 160)).astype(np.uint8)
    small = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)  # another row, another size
    cells = [[image, labels, labels, image], [small, small, None, small]]
    path = qualitative_grid(cells, tmp_path / "grid.png", ["image", "label", "R", "vkgl"],
                            ["p1 / 000123", "p2 / 000007"], cell_width=200, made_by=MADE_BY)
    (w, h), info = _png(path, 4 * 200, 2 * 150)
    assert w < 4 * 200 + 150 and h < 2 * 150 + 150 and info["Description"] == MADE_BY
    with pytest.raises(ValueError, match="column titles"):
        qualitative_grid([[image]], tmp_path / "bad.png", ["a", "b"], ["r"])
    with pytest.raises(ValueError, match="uint8"):
        qualitative_grid([[image.astype(np.float32)]], tmp_path / "bad.png", ["a"], ["r"])


def test_two_writers_of_one_report_never_collide(tmp_path):
    """Two `cv` processes writing the same tables (issue 17): the fixed temporary names made one writer's
    rename find the other's temporary file gone (FileNotFoundError); each file is now some writer's whole file."""
    import threading

    rows, info = _toy()
    errors: list[BaseException] = []

    def writer():
        try:
            for _ in range(4):
                write_tables(rows, info, tmp_path / "report", MADE_BY, n_boot=50)
                boxplot(rows, tmp_path / "report" / "box.png", made_by=MADE_BY)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
    threads = [threading.Thread(target=writer) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(p.name for p in (tmp_path / "report").iterdir() if p.name.startswith(".")) == []
    assert json.loads((tmp_path / "report" / "table1.json").read_text())["rows"]


def test_versus_image_only_takes_the_best_image_only_method_and_a_t_interval_over_the_folds():
    from scipy import stats

    from tipseg.engine.report_markdown import robustness_table
    from tipseg.engine.robustness import fold_means, versus_image_only

    rows = [{"label": "unet", "fold": f, "seed": s, "tip_dice": v} for f, s, v in
            (("a", 0, 0.5), ("a", 1, 0.7), ("b", 0, 0.4), ("c", 0, 0.5))]
    rows += [{"label": "swin", "fold": f, "seed": 0, "tip_dice": 0.3} for f in "abc"]
    unet = fold_means(rows, "unet")
    assert unet == {"a": pytest.approx(0.6), "b": 0.4, "c": 0.5}  # fold a: the mean of its two seeds
    kin = {("colleoni", 1.0): {"a": 0.7, "b": 0.5, "c": 0.5}, ("colleoni", 3.0): {"a": 0.5, "b": 0.3}}
    (x1, x3) = versus_image_only(kin, {"unet": unet, "swin": fold_means(rows, "swin")})
    assert x1["versus"] == "unet" and x1["folds"] == 3 and x1["ahead"] == 2
    d = np.array([0.1, 0.1, 0.0])
    half = stats.t.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)
    assert x1["mean_diff"] == pytest.approx(d.mean()) and x1["t_low"] == pytest.approx(d.mean() - half)
    assert x3["folds"] == 2 and x3["mean_diff"] == pytest.approx(-0.1) and x3["ahead"] == 0
    assert versus_image_only(kin, {}) == []
    pts = [{"label": "colleoni", "scale": s, "tip_dice": 0.5} for s in (1.0, 3.0)]
    md = robustness_table(pts, versus=[x1, x3])
    assert "| colleoni | +6.7 [" in md and "-10.0 [" in md and ", 0/2 |" in md
