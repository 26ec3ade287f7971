"""``tipseg evaluate``: score a network on a procedure of any dataset in our format.

Each test frame is letterboxed into the network's input, predicted, and the logits are cropped and
resized back to the label's size before the argmax, so scores are computed on the original labels
(``tipseg.engine.metrics``: Dice, IoU per part and for the whole instrument, empty-mask convention).
With ``test_time="bn"`` (the paper's test-time BN update, on by default) the BatchNorm statistics are
first re-estimated on the test procedure's images and renders (no labels); ``tent`` also adapts the BN
affine parameters; ``none`` scores the trained weights as they are.
"""

from __future__ import annotations

import copy
import csv
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from tipseg.atomic import atomic_open, write_json_atomic, write_png_atomic
from tipseg.config import CorrectionConfig, RenderConfig, TestTimeConfig, TrainConfig
from tipseg.correction.closed_loop import ClosedLoop, CorrectedRenders, summarise_steps
from tipseg.data.fingerprint import generator_version
from tipseg.data.format import require_kinematics
from tipseg.data.torch_dataset import FrameSet
from tipseg.engine.metrics import SCORE_KEYS, image_scores, summarise
from tipseg.engine.test_time import adapt
from tipseg.errors import TipsegError
from tipseg.models.registry import IMAGE_ONLY_LABELS
from tipseg.parts import PARTS
from tipseg.progress import track

ROW_KEYS = ("method", "label", "seed", "fold", "frame_id", *SCORE_KEYS, "tip_empty")


def _batches(frames: FrameSet, batch_size: int, device):
    for batch in DataLoader(frames, batch_size=batch_size, shuffle=False):
        yield batch["image"].to(device), batch["render"].to(device), batch["index"].tolist()


def adaptation_batches(frames: FrameSet, batch_size: int, device):
    """(image, render) batches for test-time BN; a trailing batch of one image is left out when there are
    others (BatchNorm cannot take the statistics of one value per channel, e.g. DeepLabV3's pooled branch)."""
    for image, render, _ in _batches(frames, max(2, batch_size), device):
        if image.shape[0] > 1 or len(frames) == 1:
            yield image, render


def node_cosine(nodes: list[torch.Tensor]) -> dict | None:
    """Mean cosine between the same graph node of different test images (near 1: the node ignores the image)."""
    if not nodes:
        return None
    h = torch.nn.functional.normalize(torch.cat(nodes).float(), dim=-1)  # (N, 3, D)
    n = h.shape[0]
    if n < 2:
        return None
    out = {}
    for v, part in enumerate(PARTS):
        sim = h[:, v] @ h[:, v].T
        out[part] = round(float((sim.sum() - sim.diagonal().sum()) / (n * (n - 1))), 4)
    return out


def predict_frames(net, frames: FrameSet, batch_size: int = 4, device="cpu", predictions_dir: Path | None = None,
                   nodes: list | None = None):
    """Yield ``(index, label-size prediction uint8)`` per frame; VKGL's image-graph node states are appended
    to ``nodes`` (one (B, 3, D) tensor per batch) when a list is given."""
    net.eval()
    with torch.inference_mode():
        for image, render, idx in _batches(frames, batch_size, device):
            out = net(image, render)
            if nodes is not None and getattr(out, "nodes_img", None) is not None:
                nodes.append(out.nodes_img.cpu())
            for k, i in enumerate(idx):
                pred = frames.letterbox(i).labels_back(out.logits[k])
                if predictions_dir is not None:
                    _write_prediction(predictions_dir, frames, i, pred)
                yield i, pred


def _write_prediction(folder: Path, frames: FrameSet, i: int, pred: np.ndarray) -> None:
    """The label PNG of frame ``i`` (temporary file + rename; a failed write raises TipsegError)."""
    proc, idx = frames.frames[i]
    rec = frames.dataset.procedures[proc].record(idx)
    folder.mkdir(parents=True, exist_ok=True)
    write_png_atomic(folder / f"{rec.frame_id}.png", pred)


def labelled_frames(dataset, procedure: str, tolerance_s: float) -> list:
    """Every frame of ``procedure`` with its labels, arm instances and kinematics, read once (no image is
    decoded: the network's inputs come from a FrameSet)."""
    proc = dataset.procedures[procedure]
    out = []
    for i in range(len(proc.frames)):
        frame = proc.load_frame(i, tolerance_s, load_left=False, load_right=False, load_labels=True)
        if frame.labels is None:
            raise TipsegError(f"frame {frame.frame_id} has no label file; it cannot be scored", proc.folder / "frames.csv")
        out.append(frame)
    return out


def close_the_loop(dataset, procedure: str, frames: list, predictions: dict[int, np.ndarray], renders,
                   render: RenderConfig, config: CorrectionConfig) -> tuple[ClosedLoop, dict, CorrectedRenders]:
    """The closed loop over ``procedure``'s predicted frames (time order): each first-pass prediction corrects
    that frame's kinematics and R is re-rendered. ``frames``: :func:`labelled_frames`. Returns the loop, its
    step per frame index, and the corrected R read like a render cache."""
    cam = dataset.procedures[procedure].camera_left
    loop = ClosedLoop(dataset.instrument_models(), render, config)
    corrected = CorrectedRenders(renders)
    steps = {}
    for i in sorted(predictions, key=lambda i: frames[i].timestamp_s):
        f = frames[i]
        steps[i] = loop.step(cam, f.kinematics, predictions[i], f.labels, f.instances)
        corrected.renders[(procedure, i)] = steps[i].render.labels
    return loop, steps, corrected


def evaluate_network(net, cfg: TrainConfig, dataset, procedure: str, renders, test_time: str = "bn",
                     batch_size: int | None = None, device="cpu", predictions_dir: Path | None = None,
                     correction=None, correction_out: Path | None = None) -> tuple[list[dict], dict]:
    """(per-image rows, summary) of ``net`` on ``procedure``; ``net`` is adapted on a copy, never in place.

    Each frame's image is decoded once (the FrameSet keeps it for the adaptation and every pass) and its
    labels are read once. ``correction`` (a CorrectionConfig; kinematics methods only) closes the loop
    (:class:`tipseg.correction.ClosedLoop`): the predictions correct the kinematics, R is re-rendered and
    the network runs again; the rows and summary are the second pass's, with the first pass's summary as
    ``open_loop`` and the correction's figures as ``correction`` (its corrected kinematics and hand-eye go
    to ``correction_out``)."""
    batch_size = batch_size or cfg.model.batch_size
    proc = dataset.procedures[procedure]
    refs = [(procedure, i) for i in range(len(proc.frames))]
    if not refs:
        raise TipsegError(f"procedure {procedure} has no frames", proc.folder / "frames.csv")
    inputs = FrameSet(dataset, refs, cfg.model.input_hw, renders, labels=False)
    labelled = labelled_frames(dataset, procedure, inputs.tolerance_s)
    net = copy.deepcopy(net).to(device)
    t0 = time.perf_counter()
    adapted = adapt(net, adaptation_batches(inputs, batch_size, device), TestTimeConfig(mode=test_time))
    closed = correction is not None and renders is not None
    nodes: list = []

    def score(frames, out_dir):
        rows, preds = [], {}
        nodes.clear()
        for i, pred in track(predict_frames(net, frames, batch_size, device, out_dir, nodes),
                             f"evaluating {procedure} (test-time {test_time})", total=len(refs)):
            rows.append({"method": cfg.method, "label": cfg.label, "seed": cfg.seed, "fold": procedure,
                         "frame_id": proc.record(i).frame_id, **image_scores(pred, labelled[i].labels)})
            preds[i] = pred
        return rows, preds

    rows, preds = score(inputs, None if closed else predictions_dir)
    extra = {}
    if closed:
        extra["open_loop"] = summarise(rows)
        loop, steps, corrected = close_the_loop(dataset, procedure, labelled, preds, renders, cfg.render, correction)
        rows, _ = score(inputs.with_renders(corrected), predictions_dir)
        per_frame = {proc.record(i).frame_id: step.row() for i, step in steps.items()}
        for r in rows:
            r.update(per_frame.get(r["frame_id"], {}))
        extra["correction"] = summarise_steps(list(per_frame.values())) | {"config": correction.model_dump(mode="json")}
        if correction_out is not None:
            loop.write(correction_out)
    summary = summarise(rows) | extra | {"test_time": adapted, "seconds": round(time.perf_counter() - t0, 2)}
    cos = node_cosine(nodes)
    if cos is not None:
        summary["node_cosine_between_images"] = cos
    return rows, summary


def measure_fps(net, input_hw: tuple[int, int], runs: int = 20, warmup: int = 3, device="cpu") -> float:
    """Network-only frames per second at batch 1 and the preset's input size (inference_mode)."""
    net = net.eval().to(device)
    image = torch.randn(1, 3, *input_hw, device=device)
    render = torch.randint(0, 4, (1, *input_hw), device=device)
    with torch.inference_mode():
        for _ in range(warmup):
            net(image, render)
        t0 = time.perf_counter()
        for _ in range(runs):
            net(image, render)
        if device != "cpu" and torch.cuda.is_available():
            torch.cuda.synchronize()
    return round(runs / (time.perf_counter() - t0), 2)


#: per-image columns the closed loop adds, in the order the result files have them
CLOSED_LOOP_KEYS = ("render_tip_iou_before", "render_tip_iou_after", "tip_offset_px_before", "tip_offset_px_after",
                    "correction_ms")


def write_rows(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = list(ROW_KEYS) + [k for k in CLOSED_LOOP_KEYS if rows and k in rows[0]]
    with atomic_open(path, "w", newline="") as f:  # a unique temporary name: two writers never share one
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.5f}" if isinstance(r.get(k), float) else r.get(k, "")) for k in keys})


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in SCORE_KEYS:
            r[k] = float(r[k])
        r["seed"] = int(r["seed"])
        r["tip_empty"] = r["tip_empty"] in ("True", "true", "1")
    return rows


def evaluate_checkpoint(ckpt_path, dataset, procedure: str, test_time: list[str] | tuple[str, ...] = ("bn", "none"),
                        out: str | Path | None = None, cache_dir=None, device: str = "cpu",
                        expect_method: str | None = None, expect_preset: str | None = None, correction=None) -> dict:
    """Score a checkpoint on ``procedure`` under each test-time mode; writes per-image CSVs + JSON to ``out``.
    ``correction`` (a CorrectionConfig) closes the loop (:func:`evaluate_network`); its corrected kinematics
    and hand-eye go to ``out/correction-<mode>/``."""
    from tipseg.data import read_dataset
    from tipseg.data.render_cache import RenderCache
    from tipseg.data.splits import check_procedures
    from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
    from tipseg.models import uses_kinematics
    from tipseg.provenance import provenance

    ckpt = load_checkpoint(ckpt_path, expect_method, expect_preset)
    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    check_procedures(ds, [procedure])
    needs_r = uses_kinematics(ckpt.config.method, ckpt.config.model)
    if needs_r:
        require_kinematics(ds, [procedure], ckpt.config.label, IMAGE_ONLY_LABELS)
    if needs_r and not ds.instruments:
        raise TipsegError(f"{ckpt.config.label} needs kinematics; the dataset has no instruments", f"{ds.root}/dataset.yaml")
    out = Path(out) if out is not None else None
    if out is not None and out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder", out)
    net = build_from_checkpoint(ckpt)
    renders = RenderCache(ds, ckpt.config.render, cache_dir) if needs_r else None
    result = {"checkpoint": str(ckpt.path), "method": ckpt.config.method, "label": ckpt.config.label,
              "preset": ckpt.preset, "dataset": str(ds.root), "generator_version": generator_version(ds),
              "procedure": procedure, "modes": {}}
    if correction is not None and not needs_r:
        raise TipsegError(f"--correct-kinematics needs a kinematics method; {ckpt.config.label} uses no R")
    for mode in test_time:
        rows, summary = evaluate_network(net, ckpt.config, ds, procedure, renders, mode, device=device,
                                         correction=correction,
                                         correction_out=out / f"correction-{mode}" if out is not None and correction else None)
        result["modes"][mode] = summary
        if out is not None:
            write_rows(out / f"per_image_tt-{mode}.csv", rows)
    result["provenance"] = provenance(ckpt.config.model_dump(mode="json"), ckpt.config.seed, diff_dir=out)
    if out is not None:
        write_json_atomic(out / "evaluation.json", result)
    return result
