"""Does the part graph matter? Measures on a trained VKGL that say whether its nodes carry the image.

The raw cosine between two images' node states says little: vectors with a large common mean have cosines
near 1 even when they vary. These measures are centred, and one of them is causal:

* **between-image share** of node v in a graph: ``tr Cov_n(h_v) / E_n ||h_v||^2`` over the test images n,
  the part of the node's second moment that changes from image to image (0: a fixed slot, the same vector
  for every frame; 1: no common part at all);
* **attention spread**: the channel attention ``a = sigmoid(H)`` of the graph, its standard deviation over
  images averaged over channels, and the share of channels that are saturated (``a < 0.02`` or
  ``a > 0.98`` on every image: constant gates);
* **intervention**: at test time the graph's node states (all three, or one node at a time) are replaced
  by their mean over the procedure's images, ``a`` is recomputed from them, and the procedure is scored
  again. The paired change of tip Dice (intervened - normal, over the images, with a t interval) is what
  the graph's image-to-image variation is worth to the output. Near 0: the graph acts as a fixed
  channel scale, whatever its node statistics say.
* **the skips' trust** (``+skips``, :mod:`tipseg.models.render_gate`): per part, the trust t_v's mean and spread
  over the images, its Spearman correlation with how right this frame's R is (the Dice of R's part v against the
  label, R brought back to the label's size), and the same intervention with t fixed at its procedure mean, at 1
  (R always trusted) and at 0 (R's parts left out of the skips).
* **the fallback's selection** (``+fallback``, :mod:`tipseg.models.fallback`): the R-guided branch's weight s, its
  mean over all pixels and over the pixels where R has a part, the spread of that per-image mean, its Spearman
  correlation with how right this frame's R is (the mean Dice of R's parts present), and the tip Dice change
  with s fixed at its mean, at 1 (the R-guided branch alone) and at 0 (the image branch alone).

Written by hand: no library computes these for a PyG part graph; forward hooks on the two
:class:`~tipseg.models.part_graph.PartGraph` modules do the capture and the intervention, so the network's
code is not touched.
"""

from __future__ import annotations

import copy
from contextlib import contextmanager, nullcontext

import numpy as np
import torch
from scipy import stats

from tipseg.config import TestTimeConfig, TrainConfig
from tipseg.data.torch_dataset import FrameSet
from tipseg.engine.evaluate import adaptation_batches, labelled_frames, predict_frames
from tipseg.engine.metrics import image_scores
from tipseg.engine.test_time import adapt
from tipseg.errors import TipsegError
from tipseg.models.base import render_one_hot
from tipseg.models.part_graph import NUM_PARTS, PartGraphOutput
from tipseg.parts import PARTS

#: The graphs of a VKGL by the attribute that holds them.
GRAPHS = {"image": "image_graph", "kinematics": "kin_graph"}
#: A gate this close to 0 or 1 on every image counts as saturated.
SATURATED = 0.02


def graphs_of(net) -> dict:
    """``{"image": PartGraph, "kinematics": PartGraph}`` for the graphs ``net`` has (none for other methods)."""
    return {name: getattr(net, attr) for name, attr in GRAPHS.items() if getattr(net, attr, None) is not None}


def node_statistics(nodes: torch.Tensor) -> dict:
    """Centred statistics of one graph's node states ``(N, 3, D)`` over N images (module docstring)."""
    h = nodes.double()
    if h.ndim != 3 or h.shape[1] != NUM_PARTS or h.shape[0] < 2:
        raise ValueError(f"need (N >= 2, {NUM_PARTS}, D) node states, got {tuple(h.shape)}")
    centred = h - h.mean(0, keepdim=True)
    between = centred.pow(2).sum(-1).mean(0) / h.pow(2).sum(-1).mean(0).clamp_min(1e-12)  # (3,)
    a = torch.sigmoid(h)  # (N, 3, D): the graph's channel attention, partition by partition
    spread = a.std(0)  # (3, D)
    saturated = ((a < SATURATED).all(0) | (a > 1 - SATURATED).all(0)).double()  # (3, D)
    out = {}
    for v, part in enumerate(PARTS):
        out[part] = {"between_image_share": round(float(between[v]), 4),
                     "attention_std": round(float(spread[v].mean()), 4),
                     "attention_saturated_share": round(float(saturated[v].mean()), 4)}
    return out


@contextmanager
def capture_nodes(graphs: dict):
    """Append each graph's node states (B, 3, D) per forward pass to ``store[name]``."""
    store = {name: [] for name in graphs}
    handles = [g.register_forward_hook(lambda m, i, o, name=name: store[name].append(o.nodes.detach().cpu()))
               for name, g in graphs.items()]
    try:
        yield store
    finally:
        for h in handles:
            h.remove()


@contextmanager
def replace_nodes(graph, mean_nodes: torch.Tensor, which: tuple[int, ...]):
    """While active, ``graph``'s nodes ``which`` are its procedure means ``mean_nodes`` (3, D) for every image:
    the attention and the deep-supervision heads are recomputed from them (equation 1 with H^K fixed)."""

    def hook(module, inputs, out: PartGraphOutput):
        f = inputs[0]
        nodes = out.nodes.clone()
        for v in which:
            nodes[:, v] = mean_nodes[v].to(nodes)
        attended = f * torch.sigmoid(nodes).reshape(f.shape[0], -1, 1, 1)
        return PartGraphOutput(attended, nodes, module.ds_head(attended))

    handle = graph.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


@contextmanager
def capture_output(module, store: list):
    """Append ``module``'s output (detached, on the CPU) to ``store`` per forward pass."""
    handle = module.register_forward_hook(lambda m, i, o: store.append(o.detach().cpu()))
    try:
        yield store
    finally:
        handle.remove()


@contextmanager
def replace_output(module, value: torch.Tensor):
    """While active, ``module`` returns ``value`` (broadcast to its batch) for every input."""
    handle = module.register_forward_hook(lambda m, i, o: value.to(o).expand_as(o).clone())
    try:
        yield
    finally:
        handle.remove()


def render_part_dice(frames: FrameSet, labelled: list) -> np.ndarray:
    """(N, 3): the Dice of R's base, wrist and tip against the label's, per frame (R at the label's size)."""
    out = np.zeros((len(frames), NUM_PARTS))
    for i in range(len(frames)):
        one_hot = render_one_hot(frames[i]["render"][None].long(), torch.float32)
        scores = image_scores(frames.letterbox(i).labels_back(one_hot), labelled[i].labels)
        out[i] = [scores[f"{part}_dice"] for part in PARTS]
    return out


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return round(float(stats.spearmanr(a, b).statistic), 4)


def trust_diagnostics(trust: torch.Tensor, render_dice: np.ndarray, normal: np.ndarray, score, module) -> dict:
    """The module docstring's trust measures: ``trust`` (N, 3) captured on the normal pass, ``render_dice`` (N, 3),
    ``normal`` the tip Dice per image, ``score()`` a re-scoring pass, ``module`` the RenderTrust to override."""
    t = trust.double().numpy()
    parts = {part: {"mean": round(float(t[:, v].mean()), 4), "std": round(float(t[:, v].std()), 4),
                    "min": round(float(t[:, v].min()), 4), "max": round(float(t[:, v].max()), 4),
                    "spearman_with_render_dice": _spearman(t[:, v], render_dice[:, v]),
                    "render_dice_mean": round(float(render_dice[:, v].mean()), 4)}
             for v, part in enumerate(PARTS)}
    changes = {}
    for label, value in (("mean", trust.mean(0, keepdim=True)), ("one", torch.ones(1, NUM_PARTS)),
                         ("zero", torch.zeros(1, NUM_PARTS))):
        with replace_output(module, value):
            changes[label] = _paired(normal, score())
    return {"parts": parts, "tip_dice_change_with_trust": changes}


def render_dice_of_present(render_dice: np.ndarray, renders: torch.Tensor) -> np.ndarray:
    """(N,): per frame the mean Dice of the parts R renders (``render_dice`` (N, 3); ``renders`` (N, H, W) labels),
    NaN where R renders none. A part R misses entirely counts (Dice 0); one absent from R does not, even where the
    label lacks it too (Dice 1 by convention)."""
    present = np.stack([(renders == v + 1).flatten(1).any(1).cpu().numpy() for v in range(NUM_PARTS)], axis=1)
    total = np.where(present, render_dice, 0.0).sum(1)
    count = present.sum(1)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def selection_diagnostics(selects: torch.Tensor, frames: FrameSet, render_dice: np.ndarray, normal: np.ndarray,
                          score, module) -> dict:
    """The module docstring's selection measures: ``selects`` (N, 1, H, W) captured on the normal pass."""
    s = selects[:, 0].double()
    renders = torch.stack([frames[i]["render"] for i in range(len(frames))]).to(s.device)
    on_r = renders > 0
    per_image = torch.where(on_r.any((1, 2)), (s * on_r).sum((1, 2)) / on_r.sum((1, 2)).clamp_min(1), s.mean((1, 2)))
    dice = render_dice_of_present(render_dice, renders)
    changes = {}
    for label, value in (("mean", s.mean().float()), ("one", torch.ones(())), ("zero", torch.zeros(()))):
        with replace_output(module, value):
            changes[label] = _paired(normal, score())
    m = per_image.numpy()
    has = ~np.isnan(dice)
    return {"mean": round(float(s.mean()), 4), "mean_on_render": round(float(m.mean()), 4),
            "std_on_render_over_images": round(float(m.std()), 4), "min_on_render": round(float(m.min()), 4),
            "max_on_render": round(float(m.max()), 4), "spearman_with_render_dice": _spearman(m[has], dice[has]),
            "tip_dice_change_with_selection": changes}


def _paired(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean of ``b - a`` with a 95 % t interval over the images."""
    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    mean = float(d.mean())
    if len(d) < 2 or float(d.std(ddof=1)) == 0.0:
        return {"mean": round(mean, 4), "t_low": round(mean, 4), "t_high": round(mean, 4), "n": len(d)}
    half = float(stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return {"mean": round(mean, 4), "t_low": round(mean - half, 4), "t_high": round(mean + half, 4), "n": len(d)}


def diagnose_network(net, cfg: TrainConfig, dataset, procedure: str, renders, test_time: str = "bn",
                     batch_size: int | None = None, device="cpu") -> dict:
    """The module docstring's measures for ``net`` (a VKGL with at least one graph) on ``procedure``.

    ``net`` is adapted (test-time ``test_time``) on a copy, as :func:`tipseg.engine.evaluate.evaluate_network`
    does; every pass then scores the same adapted weights."""
    batch_size = batch_size or cfg.model.batch_size
    graphs = graphs_of(net)
    if not graphs:
        raise TipsegError(f"{cfg.label} has no part graph to diagnose (variants with one: vis+gcn, vis+kin+gcn, full)")
    proc = dataset.procedures[procedure]
    refs = [(procedure, i) for i in range(len(proc.frames))]
    if len(refs) < 2:
        raise TipsegError(f"procedure {procedure} has {len(refs)} frame(s); the diagnostics need at least 2",
                          proc.folder / "frames.csv")
    inputs = FrameSet(dataset, refs, cfg.model.input_hw, renders, labels=False)
    labelled = labelled_frames(dataset, procedure, inputs.tolerance_s)
    net = copy.deepcopy(net).to(device)
    adapted = adapt(net, adaptation_batches(inputs, batch_size, device), TestTimeConfig(mode=test_time))
    graphs = graphs_of(net)

    def tip_dice() -> np.ndarray:
        scores = {i: image_scores(pred, labelled[i].labels)["tip_dice"]
                  for i, pred in predict_frames(net, inputs, batch_size, device)}
        return np.array([scores[i] for i in range(len(refs))])

    trust_module, select_module = getattr(net, "trust", None), getattr(net, "select", None)
    trusts: list = []
    selects: list = []
    with capture_nodes(graphs) as store, \
            (capture_output(trust_module, trusts) if trust_module is not None else nullcontext()), \
            (capture_output(select_module, selects) if select_module is not None else nullcontext()):
        normal = tip_dice()
    nodes = {name: torch.cat(store[name]) for name in graphs}
    result = {"procedure": procedure, "images": len(refs), "test_time": adapted,
              "tip_dice": round(float(normal.mean()), 4), "graphs": {}}
    for name, graph in graphs.items():
        mean_nodes = nodes[name].mean(0)
        interventions = {}
        for label, which in (("all_nodes", tuple(range(NUM_PARTS))), *((p, (v,)) for v, p in enumerate(PARTS))):
            with replace_nodes(graph, mean_nodes, which):
                interventions[label] = _paired(normal, tip_dice())
        result["graphs"][name] = {"nodes": node_statistics(nodes[name]),
                                  "tip_dice_change_with_mean_nodes": interventions}
    render_dice = render_part_dice(inputs, labelled) if trust_module is not None or select_module is not None else None
    if trust_module is not None:
        result["trust"] = trust_diagnostics(torch.cat(trusts), render_dice, normal, tip_dice, trust_module)
    if select_module is not None:
        result["selection"] = selection_diagnostics(torch.cat(selects), inputs, render_dice, normal, tip_dice,
                                                    select_module)
    return result


def diagnose_checkpoint(ckpt_path, dataset, procedures: list[str], test_time: str = "bn", cache_dir=None,
                        device: str = "cpu") -> dict:
    """:func:`diagnose_network` of a checkpoint on each of ``procedures``, with provenance."""
    from tipseg.data import read_dataset
    from tipseg.data.fingerprint import dataset_identity
    from tipseg.data.format import require_kinematics
    from tipseg.data.render_cache import RenderCache
    from tipseg.data.splits import check_procedures
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
    from tipseg.models import uses_kinematics
    from tipseg.models.registry import IMAGE_ONLY_LABELS
    from tipseg.progress import track
    from tipseg.provenance import provenance

    ckpt = load_checkpoint(ckpt_path)
    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    check_procedures(ds, procedures)
    needs_r = uses_kinematics(ckpt.config.method, ckpt.config.model)
    if needs_r:
        require_kinematics(ds, procedures, ckpt.config.label, IMAGE_ONLY_LABELS)
    net = build_from_checkpoint(ckpt)
    renders = RenderCache(ds, ckpt.config.render, cache_dir) if needs_r else None
    per = {p: diagnose_network(net, ckpt.config, ds, p, renders, test_time, device=device)
           for p in track(procedures, "diagnosing", total=len(procedures))}
    return {"checkpoint": str(ckpt.path), "method": ckpt.config.method, "label": ckpt.config.label,
            "preset": ckpt.preset, "dataset": str(ds.root), **dataset_identity(ds), "test_time": test_time,
            "procedures": per,
            "provenance": provenance(ckpt.config.model_dump(mode="json"), ckpt.config.seed)}
