"""The part-graph diagnostics (issue 20 step 1): centred node statistics and the mean-node intervention."""

from __future__ import annotations

import torch

from tipseg.engine.graph_diagnostics import (
    capture_nodes,
    diagnose_checkpoint,
    graphs_of,
    node_statistics,
    replace_nodes,
)


def test_between_image_share_is_zero_for_fixed_slots_and_near_one_without_a_common_part():
    g = torch.Generator().manual_seed(0)
    fixed = torch.randn(1, 3, 16, generator=g).repeat(50, 1, 1)  # every image the same vector: raw cosine 1
    varying = torch.randn(50, 3, 16, generator=g)
    offset = varying * 0.1 + 5.0  # a large common mean: raw cosines near 1, but it does vary
    s_fixed, s_var, s_off = node_statistics(fixed), node_statistics(varying), node_statistics(offset)
    for part in ("base", "wrist", "tip"):
        assert s_fixed[part]["between_image_share"] < 1e-9
        assert s_fixed[part]["attention_std"] < 1e-9
        assert s_var[part]["between_image_share"] > 0.9
        assert 0.0 < s_off[part]["between_image_share"] < 0.01  # it varies, a little, around a big mean
        assert s_off[part]["attention_saturated_share"] == 1.0  # sigmoid(~5) > 0.98 on every image
        assert s_var[part]["attention_saturated_share"] == 0.0


def test_mean_node_intervention_replaces_the_gates_and_own_nodes_change_nothing(tiny_vkgl):
    """Under the intervention the graph's output features are F * sigmoid(the given nodes): a node set to its
    own value leaves the network's output as it was, a node set to -30 shuts its partition's channels."""
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint

    best, _, _ = tiny_vkgl
    net = build_from_checkpoint(load_checkpoint(best)).eval()
    graphs = graphs_of(net)
    assert set(graphs) == {"image", "kinematics"}
    g = torch.Generator().manual_seed(1)
    image = torch.randn(2, 3, *net.cfg.input_hw, generator=g)
    render = torch.randint(0, 4, (2, *net.cfg.input_hw), generator=g)
    fused: list = []
    net.fusion.register_forward_hook(lambda m, i, o: fused.append(i[0]))  # [F'_img ; F'_kin]
    with torch.no_grad(), capture_nodes(graphs) as store:
        ref = net(image, render).logits
    nodes = store["image"][0]  # (2, 3, D)
    d, c = nodes.shape[-1], net.cfg.embed_dim
    with torch.no_grad(), replace_nodes(graphs["image"], nodes[0], (0, 1, 2)):
        one = net(image[:1], render[:1]).logits  # image 0 with its own nodes: unchanged
    with torch.no_grad(), replace_nodes(graphs["image"], torch.full_like(nodes[0], -30.0), (2,)):
        net(image, render)
    assert torch.allclose(one, ref[:1], atol=1e-5)
    before, shut = fused[0], fused[-1]
    assert before[:, 2 * d:c].abs().max() > 1e-3  # the tip partition carried something
    assert shut[:, 2 * d:c].abs().max() < 1e-9  # and is shut
    assert torch.allclose(shut[:, :2 * d], before[:, :2 * d]) and torch.allclose(shut[:, c:], before[:, c:])


def test_diagnose_checkpoint_reports_both_graphs_every_node_and_its_provenance(tiny_vkgl, tiny_dataset):
    best, _, procs = tiny_vkgl
    res = diagnose_checkpoint(best, tiny_dataset, procs[:1], test_time="none")
    assert res["generator_version"] and res["dataset_fingerprint"] and res["provenance"]["git_commit"]
    per = res["procedures"][procs[0]]
    assert 0.0 <= per["tip_dice"] <= 1.0 and per["images"] >= 2
    for name in ("image", "kinematics"):
        g = per["graphs"][name]
        assert set(g["nodes"]) == {"base", "wrist", "tip"}
        assert set(g["tip_dice_change_with_mean_nodes"]) == {"all_nodes", "base", "wrist", "tip"}
        for d in g["tip_dice_change_with_mean_nodes"].values():
            assert d["t_low"] <= d["mean"] <= d["t_high"] and d["n"] == per["images"]


def test_bench_graph_error_contract_through_the_entry_point(tipseg_main, tiny_vkgl, tiny_dataset, tmp_path):
    import json

    best, _, procs = tiny_vkgl
    code, _, err = tipseg_main("bench", "graph", tmp_path / "nope.ckpt", tiny_dataset, "-p", procs[0])
    assert code == 2 and "nope.ckpt" in err and "Traceback" not in err
    taken = tmp_path / "taken.json"
    taken.write_text("{}")
    code, _, err = tipseg_main("bench", "graph", best, tiny_dataset, "-p", procs[0], "--out", taken)
    assert code == 2 and "exists" in err and taken.read_text() == "{}"
    code, _, err = tipseg_main("bench", "graph", best, tiny_dataset, "-p", procs[0], "--out", tmp_path)
    assert code == 2 and "folder" in err
    code, _, err = tipseg_main("bench", "graph", best, tiny_dataset, "-p", procs[0], "--test-time", "tent")
    assert code == 2 and "--test-time" in err
    code, _, err = tipseg_main("bench", "graph", best, tiny_dataset, "-p", "no_such_procedure")
    assert code == 2 and "no_such_procedure" in err
    code, out, _ = tipseg_main("bench", "graph", best, tiny_dataset, "-p", procs[1], "--test-time", "none", "--json",
                               "--out", tmp_path / "g.json")
    assert code == 0 and json.loads(out)["procedures"][procs[1]]["graphs"].keys() == {"image", "kinematics"}
    assert json.loads((tmp_path / "g.json").read_text())["label"] == json.loads(out)["label"]


def test_trust_diagnostics_report_the_spread_the_link_to_r_and_the_three_interventions(tiny_dataset):
    """A +skips network reports its trust: per part mean/spread, the Spearman correlation with R's Dice against the
    label, and the tip Dice change with the trust fixed at its mean, at 1 and at 0 (paired, per image)."""
    import numpy as np
    import yaml

    from tipseg.config import train_config
    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.graph_diagnostics import diagnose_network, trust_diagnostics
    from tipseg.models.registry import build_network

    cfg = train_config("tiny", kin_skips=True)
    net = build_network("vkgl", cfg.model)
    ds = read_dataset(tiny_dataset)
    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    res = diagnose_network(net, cfg, ds, proc, RenderCache(ds, cfg.render), test_time="none")
    trust = res["trust"]
    assert set(trust["parts"]) == {"base", "wrist", "tip"}
    for p in trust["parts"].values():
        assert 0.0 <= p["min"] <= p["mean"] <= p["max"] <= 1.0 and 0.0 <= p["render_dice_mean"] <= 1.0
    assert set(trust["tip_dice_change_with_trust"]) == {"mean", "one", "zero"}
    for d in trust["tip_dice_change_with_trust"].values():
        assert d["n"] == res["images"] and d["t_low"] <= d["mean"] <= d["t_high"]

    # the measures themselves: a trust that follows R's quality correlates 1, a constant one has none
    dice = np.array([[0.1, 0.5, 0.9], [0.2, 0.6, 0.3], [0.3, 0.7, 0.6]])
    calls = []

    class Module(torch.nn.Module):
        def forward(self, x):
            return torch.full((x.shape[0], 3), 0.5)

    module = Module()

    def score():
        calls.append(module(torch.zeros(3, 1)).clone())
        return np.ones(3)

    out = trust_diagnostics(torch.tensor(dice, dtype=torch.float32), dice, np.zeros(3), score, module)
    assert all(p["spearman_with_render_dice"] == 1.0 for p in out["parts"].values())
    assert out["tip_dice_change_with_trust"]["one"]["mean"] == 1.0
    assert [round(c[0, 0].item(), 6) for c in calls] == [0.2, 1.0, 0.0]  # the module's output was replaced each time
    flat = trust_diagnostics(torch.full((3, 3), 0.5), dice, np.zeros(3), score, module)
    assert flat["parts"]["tip"]["spearman_with_render_dice"] is None and flat["parts"]["tip"]["std"] == 0.0


def test_selection_diagnostics_report_the_fallback_weight_and_what_fixing_it_costs(tiny_dataset):
    """A +fallback network reports its R-guided weight s (all pixels, on R's parts, spread over images, Spearman
    with R's Dice) and the tip Dice with s fixed at its mean, at 1 (R-guided alone) and at 0 (image alone)."""
    import numpy as np
    import pytest
    import yaml

    from tipseg.config import train_config
    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.engine.graph_diagnostics import capture_output, diagnose_network
    from tipseg.models.registry import build_network

    cfg = train_config("tiny", kin_skips=True, image_fallback=True)
    net = build_network("vkgl", cfg.model)
    torch.nn.init.normal_(net.select.net[-1].weight, std=1.0)  # a selector that varies over pixels and images
    ds = read_dataset(tiny_dataset)
    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    res = diagnose_network(net, cfg, ds, proc, RenderCache(ds, cfg.render), test_time="none")
    sel = res["selection"]
    assert 0.0 < sel["min_on_render"] <= sel["mean_on_render"] <= sel["max_on_render"] < 1.0
    assert sel["std_on_render_over_images"] > 0.0
    changes = sel["tip_dice_change_with_selection"]
    assert set(changes) == {"mean", "one", "zero"} and all(c["n"] == res["images"] for c in changes.values())
    # s fixed at 1 and 0 are the two branches alone: the replaced output reaches the logits
    image, render = torch.randn(1, 3, 64, 64), torch.randint(0, 4, (1, 64, 64))
    from tipseg.engine.graph_diagnostics import replace_output

    with torch.no_grad():
        net.eval()
        with replace_output(net.select, torch.ones(())):
            out = net(image, render)
        assert torch.allclose(out.logits.softmax(1), out.logits_kin.softmax(1), atol=1e-4)
        store: list = []
        with replace_output(net.select, torch.zeros(())), capture_output(net.select, store):
            out = net(image, render)
        assert torch.allclose(out.logits.softmax(1), out.logits_img.softmax(1), atol=1e-4)
        assert len(store) == 1 and not store[0].any()  # the capture sees the replaced s
    # "how right R is": the mean Dice of the parts R renders; a part R misses counts, one it lacks does not
    from tipseg.engine.graph_diagnostics import render_dice_of_present

    renders = torch.zeros(3, 4, 4, dtype=torch.long)
    renders[0, 0, 0], renders[0, 1, 1] = 1, 3  # base and tip rendered (the tip misses: Dice 0), no wrist (Dice 1)
    renders[1, 0, 0] = 2
    dice = np.array([[0.8, 1.0, 0.0], [0.1, 0.6, 1.0], [1.0, 1.0, 1.0]])
    got = render_dice_of_present(dice, renders)
    assert got[0] == pytest.approx(0.4) and got[1] == pytest.approx(0.6) and np.isnan(got[2])
    assert "selection" not in diagnose_network(build_network("vkgl", train_config("tiny", kin_skips=True).model),
                                               cfg, ds, proc, RenderCache(ds, cfg.render), test_time="none")
