"""Benchmarks behind ``tipseg bench <what> --json``; each returns one JSON-ready dict.

Timings are wall-clock medians of several runs after warm-up, taken on whatever machine runs them;
every result carries :func:`tipseg.provenance.provenance` (config, seed, commit, machine).
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

from tipseg.errors import TipsegError


def _times_ms(fn: Callable[[], object], warmup: int, runs: int) -> list[float]:
    """Wall times in ms of ``runs`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(1000.0 * (time.perf_counter() - t0))
    return times


def _median_ms(fn: Callable[[], object], warmup: int, runs: int) -> float:
    return statistics.median(_times_ms(fn, warmup, runs))


# ---------------------------------------------------------------------------------------------------
# Model (issue 4): parameters, inference latency, training-step time
# ---------------------------------------------------------------------------------------------------
MODEL_BENCH_RUNS = {"paper": (1, 3), "cpu": (2, 10), "realtime": (2, 10), "tiny": (2, 10)}
"""(warm-up, timed runs) per preset: the paper preset at 960x960 costs seconds per forward on a CPU."""

FOLD_TRAIN_FRAMES = 160
"""Training frames of one leave-one-procedure-out fold of the ``small`` synthetic set (4 x 40)."""


def bench_model(
    presets: tuple[str, ...] = ("paper", "cpu"), seed: int = 0, train_steps: int = 10, fold: bool = False
) -> dict:
    """Parameters and per-frame inference latency of VKGL (both branches) and smp U-Net (resnet34).

    Inference: batch 1 at the preset's input size, ``torch.inference_mode``, channels-last, attention
    through SDPA. For every preset except ``paper`` also the training-step time at the preset's batch
    size (forward, L_seg + L_nc + L_ds, backward, AdamW; ``step_s`` channels-last,
    ``step_s_contiguous`` without) and the fold arithmetic ``epochs * ceil(160 / batch_size) * step_s``.
    ``fold=True`` also times a whole simulated fold (``fold`` entry): ``epochs`` epochs over 160 random
    frames in shuffled batches, then inference on 40 held-out frames, with the real losses.
    """
    import torch

    from tipseg.config import MODEL_PRESETS, preset
    from tipseg.models import UnetBaseline, build_model, count_parameters
    from tipseg.provenance import provenance

    cl = torch.channels_last
    load_start = round(os.getloadavg()[0], 2)
    results = {}
    for name in presets:
        cfg = preset(MODEL_PRESETS, name, "model preset")
        warmup, runs = MODEL_BENCH_RUNS.get(name, (2, 10))
        torch.manual_seed(seed)
        h, w = cfg.input_hw
        image = torch.randn(1, 3, h, w).contiguous(memory_format=cl)
        render = torch.randint(0, 4, (1, h, w))
        entry: dict = {"input_size": w, "input_hw": [h, w], "variant": cfg.variant, "warmup": warmup, "runs": runs}
        for key, model in (("vkgl", build_model(cfg)), ("unet_resnet34", UnetBaseline("resnet34"))):
            model = model.eval().to(memory_format=cl)
            with torch.inference_mode():
                times = _times_ms(lambda m=model, x=image, r=render: m(x, r), warmup, runs)
            entry[key] = {
                "params_m": round(count_parameters(model) / 1e6, 3),
                "latency_ms": round(statistics.median(times), 1),
                "latency_ms_min": round(min(times), 1),
            }
            del model
        entry["latency_ratio_vkgl_over_unet"] = round(entry["vkgl"]["latency_ms"] / entry["unet_resnet34"]["latency_ms"], 2)
        if name != "paper":
            entry["train"] = _bench_train_step(cfg, seed, train_steps)
            if fold:
                entry["fold"] = _simulated_fold(cfg, seed)
        results[name] = entry
    return {
        "benchmark": "model",
        "load_avg_1m_start": load_start,
        "presets": results,
        "provenance": provenance({n: MODEL_PRESETS[n].model_dump(mode="json") for n in presets}, seed),
    }


def _trainer(cfg, seed: int, memory_format) -> tuple[Callable, Callable]:
    """(train_step(image, render, target), predict(image, render)) of a fresh VKGL with AdamW."""
    import torch

    from tipseg.losses import VKGLLoss
    from tipseg.models import build_model

    torch.manual_seed(seed)
    model = build_model(cfg).to(memory_format=memory_format)
    loss_fn = VKGLLoss(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def train_step(image, render, target):
        model.train()
        opt.zero_grad(set_to_none=True)
        loss_fn(model(image.contiguous(memory_format=memory_format), render), target, render).total.backward()
        opt.step()

    def predict(image, render):
        model.eval()
        with torch.inference_mode():
            return model(image.contiguous(memory_format=memory_format), render).logits

    return train_step, predict


def _random_frames(n: int, hw: tuple[int, int], seed: int):
    import torch

    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, 3, *hw, generator=g), torch.randint(0, 4, (n, *hw), generator=g),
            torch.randint(0, 4, (n, *hw), generator=g))


def _train_step_ms(cfg, seed: int, steps: int, memory_format) -> list[float]:
    """Wall times of training steps (forward, all losses, backward, AdamW) on one fixed random batch."""
    train_step, _ = _trainer(cfg, seed, memory_format)
    batch = _random_frames(cfg.batch_size, cfg.input_hw, seed)
    return _times_ms(lambda: train_step(*batch), 2, steps)


def _simulated_fold(cfg, seed: int, test_frames: int = 40) -> dict:
    """Wall time of one fold: ``cfg.epochs`` shuffled epochs over 160 random frames, then ``test_frames``."""
    import torch

    train_step, predict = _trainer(cfg, seed, torch.channels_last)
    images, renders, targets = _random_frames(FOLD_TRAIN_FRAMES, cfg.input_hw, seed)
    g = torch.Generator().manual_seed(seed)
    epoch_s, t0 = [], time.perf_counter()
    for _ in range(cfg.epochs):
        order = torch.randperm(FOLD_TRAIN_FRAMES, generator=g)
        for i in range(0, FOLD_TRAIN_FRAMES, cfg.batch_size):
            idx = order[i : i + cfg.batch_size]
            train_step(images[idx], renders[idx], targets[idx])
        epoch_s.append(round(time.perf_counter() - t0, 1))
    train_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    for i in range(0, test_frames, cfg.batch_size):
        predict(images[i : i + cfg.batch_size], renders[i : i + cfg.batch_size])
    return {
        "train_frames": FOLD_TRAIN_FRAMES,
        "epochs": cfg.epochs,
        "train_s": round(train_s, 1),
        "elapsed_s_after_epoch": epoch_s,
        "test_frames": test_frames,
        "test_s": round(time.perf_counter() - t1, 1),
        "load_avg_1m_end": round(os.getloadavg()[0], 2),
    }


def _bench_train_step(cfg, seed: int, steps: int) -> dict:
    import torch

    times = _train_step_ms(cfg, seed, steps, torch.channels_last)
    contiguous = _train_step_ms(cfg, seed, max(3, steps // 2), torch.contiguous_format)
    step_s = statistics.median(times) / 1000.0
    steps_per_epoch = math.ceil(FOLD_TRAIN_FRAMES / cfg.batch_size)
    return {
        "batch_size": cfg.batch_size,
        "runs": steps,
        "step_s": round(step_s, 3),
        "step_s_min": round(min(times) / 1000.0, 3),
        "step_s_contiguous": round(statistics.median(contiguous) / 1000.0, 3),
        "epochs": cfg.epochs,
        "steps_per_epoch": steps_per_epoch,
        "fold_train_s_estimate": round(cfg.epochs * steps_per_epoch * step_s, 1),
    }


# ---------------------------------------------------------------------------------------------------
# Render (issue 2): kinematics -> part mask R (paper section II-B)
# ---------------------------------------------------------------------------------------------------
def bench_render(width: int = 1280, height: int = 960, runs: int = 200, seed: int = 0) -> dict:
    """Render fps of the built-in two-instrument scene, fast (decimation 10, s = 2) vs full (none, s = 1).

    ``fps`` = 1 / median wall time of ``runs`` renders after 3 warm-up renders (full: runs / 10).
    ``fps_no_culling``: the fast settings casting every ray; ``fps_plain_full``: no decimation, s = 1,
    every ray (the naive renderer). ``tip_iou_vs_full``: IoU of the fast render's tip mask against the full
    render's. ``exact_culling``:
    whether the culled fast render equals the unculled one pixel for pixel.
    """
    import numpy as np

    from tipseg.config import RENDER_PRESETS, RenderConfig
    from tipseg.data import iou
    from tipseg.instruments.scene import two_arm_scene
    from tipseg.provenance import provenance
    from tipseg.render import ArmState, KinematicsRenderer

    camera, camera_pose, arms = two_arm_scene(width, height)
    arms = [ArmState(*a) for a in arms]
    fast_cfg, full_cfg = RENDER_PRESETS["paper"], RENDER_PRESETS["full"]
    plain_cfg = RenderConfig(decimation=fast_cfg.decimation, scale=fast_cfg.scale, cull_rays=False)
    plain_full_cfg = RenderConfig(decimation=1.0, scale=1, cull_rays=False)
    fast, full, plain, plain_full = (KinematicsRenderer(c) for c in (fast_cfg, full_cfg, plain_cfg, plain_full_cfg))

    def fps_of(renderer, n):
        return 1000.0 / _median_ms(lambda: renderer.render(camera, camera_pose, arms), warmup=3, runs=n)

    fps = fps_of(fast, runs)
    fps_full = fps_of(full, max(5, runs // 10))
    fps_no_culling = fps_of(plain, max(5, runs // 10))
    fps_plain_full = fps_of(plain_full, 5)
    r_fast, r_full, r_plain = (r.render(camera, camera_pose, arms) for r in (fast, full, plain))
    a, b = r_fast.labels == 3, r_full.labels == 3
    return {
        "fps": round(fps, 1),
        "fps_full": round(fps_full, 1),
        "speedup": round(round(fps, 1) / round(fps_full, 1), 2),
        "fps_no_culling": round(fps_no_culling, 1),
        "fps_plain_full": round(fps_plain_full, 1),
        "tip_iou_vs_full": round(iou(a, b), 4),
        "exact_culling": bool(np.array_equal(r_fast.labels, r_plain.labels)),
        "rays_cast": int(r_fast.rays_cast),
        "rays_cast_full": int(r_full.rays_cast),
        "triangles": sum(arm.model.triangle_count(fast_cfg.decimation) for arm in arms),
        "triangles_full": sum(arm.model.triangle_count(1.0) for arm in arms),
        "tip_pixels_full": int(b.sum()),
        "width": width,
        "height": height,
        "runs": runs,
        "provenance": provenance({"fast": fast_cfg.model_dump(), "full": full_cfg.model_dump()}, seed),
    }


# ---------------------------------------------------------------------------------------------------
# Synthetic data (issue 3): generation speed, kinematics-vs-label agreement, look statistics
# ---------------------------------------------------------------------------------------------------
def bench_synth(preset_name: str = "small", dataset: str | None = None, seed: int = 0, workers: int | None = None,
                agreement_frames: int | None = None, look_frames: int = 10) -> dict:
    """Generate the ``preset_name`` synthetic dataset (unless ``dataset`` is given) and measure it.

    With ``dataset``, ``preset`` is None and ``provenance`` records the dataset's own generator config and
    seed (from its dataset.yaml ``meta.provenance``; None for a dataset not made by ``tipseg synth``),
    beside ``dataset_provenance``, the whole record of when and where it was generated.

    ``generation``: wall time and frames per second of ``tipseg synth`` (stereo frames written).
    ``agreement``: per procedure, the mean IoU between the tip mask rendered from the logged
    (deviated) kinematics with the paper's renderer settings and the labelled tip mask, the tip centroid
    offset in pixels, and the mean visible tip area (px). ``look``: the reference-figure statistics
    (tissue colour, speculars, vignetting, class shares) per procedure. ``domain_shift``: instrument IoU
    of a per-pixel colour classifier in-domain vs on a held-out procedure (leave-one-procedure-out).
    """
    import tempfile
    from pathlib import Path

    from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config, preset
    from tipseg.provenance import provenance
    from tipseg.synth.agreement import dataset_agreement
    from tipseg.synth.domain_shift import leave_one_procedure_out
    from tipseg.synth.generator import generate
    from tipseg.synth.stats import dataset_statistics

    base = preset(SYNTH_PRESETS, preset_name, "synth preset")
    cfg = load_config(SynthConfig, {**base.model_dump(), "seed": seed, "workers": workers or base.workers})
    load_start = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(prefix="tipseg-bench-synth-") as tmp:
        result: dict = {"preset": preset_name}
        root = Path(dataset) if dataset else Path(tmp) / "synthetic"
        if dataset is None:
            report = generate(root, cfg, progress=False)
            s = report.summary()
            result["generation"] = {"frames": s["frames"], "seconds": s["seconds"], "fps": s["frames_per_second"],
                                    "width": cfg.width, "height": cfg.height, "stereo": cfg.stereo,
                                    "workers": cfg.workers, "procedures": s["procedures"]}
        else:
            from tipseg.data import read_dataset

            made = read_dataset(root).meta.get("provenance")
            made = made if isinstance(made, dict) else {}
            result.update(preset=None, dataset=str(root), dataset_provenance=made or None)
        agreement = dataset_agreement(root, agreement_frames)
        ious = [v["tip_iou_mean"] for v in agreement.values() if v["tip_iou_mean"] is not None]
        offsets = [v["tip_offset_px_median"] for v in agreement.values() if v["tip_offset_px_median"] is not None]
        result["tip_iou_mean"] = round(sum(ious) / len(ious), 4) if ious else None
        result["tip_offset_px_median_mean"] = round(sum(offsets) / len(offsets), 1) if offsets else None
        result["agreement"] = agreement
        result["look"] = dataset_statistics(root, look_frames)
        result["domain_shift"] = leave_one_procedure_out(root)
    result["load_avg_1m_start"] = load_start
    if dataset is None:
        result["provenance"] = provenance(cfg.model_dump(mode="json"), seed)
    else:  # the measured dataset's config, not the preset's (which was not used)
        result["provenance"] = provenance(made.get("config"), made.get("seed"))
    return result


# ---------------------------------------------------------------------------------------------------
# Pipeline (issue 8): kinematics -> R -> network -> labels at the camera's size, per frame
# ---------------------------------------------------------------------------------------------------
PIPELINE_FRAMES = {"paper": 4, "cpu": 60, "realtime": 60, "tiny": 20}
"""Frames streamed per preset (the paper preset costs seconds per frame on a CPU)."""


def _scene_stream(width: int, height: int):
    """``(camera, instruments, kinematics, log)`` of the two-arm scene for the stream benchmarks; ``log``
    is a kinematics log that gives every frame the scene's kinematics."""
    from tipseg.data.kinematics import ArmKinematics, FrameKinematics
    from tipseg.instruments.scene import two_arm_scene

    camera, camera_pose, arms = two_arm_scene(width, height)
    instruments = {f"type{i}": m for i, (m, _, _) in enumerate(arms)}
    kin = FrameKinematics(0.0, camera_pose, {f"psm{i + 1}": ArmKinematics(f"psm{i + 1}", f"type{i}", poses, jaw, 0.0)
                                             for i, (_, poses, jaw) in enumerate(arms)})

    class _Log:
        def match(self, t, tol, where=None, mode="nearest"):
            return kin

    return camera, instruments, kin, _Log()


def _procedure_stream(dataset: str, procedure: str, width: int, height: int, n: int):
    """``(camera, instruments, frames, log)``: the first ``n`` frames of a dataset procedure, each resized to
    ``width`` x ``height`` with the camera scaled to match, and a log giving each frame its own kinematics."""
    import cv2

    from tipseg.data import read_dataset
    from tipseg.errors import TipsegError
    from tipseg.geometry import PinholeCamera
    from tipseg.instruments import load_instrument

    ds = read_dataset(dataset)
    if procedure not in ds.procedures:
        raise TipsegError(f"no procedure {procedure!r} in {dataset} (it has {', '.join(ds.procedures)})")
    proc = ds.procedures[procedure]
    cam0 = proc.camera_left
    camera = PinholeCamera(cam0.fx * width / cam0.width, cam0.fy * height / cam0.height,
                           cam0.cx * width / cam0.width, cam0.cy * height / cam0.height, width, height)
    frames, kin = [], {}
    for i in range(min(n, len(proc.frames))):
        f = proc.load_frame(i, load_right=False)
        frames.append((0.1 * i, cv2.resize(f.left, (width, height), interpolation=cv2.INTER_LINEAR)))
        kin[i] = f.kinematics

    class _Log:
        def match(self, t, tol, where=None, mode="nearest"):
            return kin[round(t / 0.1)]

    return camera, {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}, frames, _Log()


def _timed_stream(seg, stream_frames, log, camera, n: int) -> dict:
    """fps (after one warm-up frame), p50/p95 latency and the median split of ``seg.stream`` over the frames."""
    import numpy as np

    out = []
    it = seg.stream(stream_frames, log, camera)
    next(it)  # warm-up frame
    t0 = time.perf_counter()
    for r in it:
        out.append(r.prediction.timings_ms)
    wall = time.perf_counter() - t0
    lat = [sum(t.values()) for t in out]
    return {"fps": round(n / wall, 2), "latency_ms_p50": round(float(np.percentile(lat, 50)), 1),
            "latency_ms_p95": round(float(np.percentile(lat, 95)), 1),
            "split_ms": {k: round(float(np.median([t[k] for t in out])), 1) for k in out[0]}}


def bench_pipeline(presets: tuple[str, ...] = ("cpu", "paper"), width: int = 1280, height: int = 960,
                   frames: int | None = None, seed: int = 0, method: str = "vkgl", checkpoint: str | None = None,
                   dataset: str | None = None, procedure: str | None = None, closed_loop: bool = False) -> dict:
    """End-to-end fps of ``Segmenter.stream`` (its default: pipelined on a GPU, one frame after the other
    on a CPU) at ``width`` x ``height``, against network-only fps in the same run.

    Frames: the built-in two-arm scene with random images and random weights (speed does not depend on the
    weights, except the label mapping, which takes its slow whole-map path on an untrained network's
    boundaries everywhere), or, with ``checkpoint`` + ``dataset`` + ``procedure``, a trained network on a
    procedure's frames resized to ``width`` x ``height`` (camera scaled to match).

    ``fps`` = frames / wall time of the stream after one warm-up frame; ``latency_ms_p50/p95``: per frame,
    from the start of its preparation to its labels; ``split_ms``: median render, network and other
    (letterbox, normalise, labels back at the camera's size) per frame; ``network_only_fps``: the network
    alone on the same input tensors, batch 1, ``torch.inference_mode``. ``closed_loop``: the same stream
    again with ``Segmenter.correct_kinematics`` (network, correction, re-render, network), as
    ``closed_loop`` beside the open-loop figures.
    """
    import numpy as np
    import torch

    from tipseg.config import MODEL_PRESETS, TrainConfig, preset
    from tipseg.errors import TipsegError
    from tipseg.inference.segmenter import Segmenter
    from tipseg.models import build_network
    from tipseg.provenance import provenance

    if checkpoint is not None:
        if not (dataset and procedure):
            raise TipsegError("a checkpoint is benchmarked on real frames: give --dataset and --procedure too")
        seg0 = Segmenter.from_checkpoint(checkpoint)
        presets, method = (seg0.preset,), seg0.config.method
    results, load_start, configs = {}, round(os.getloadavg()[0], 2), {}
    for name in presets:
        n = frames or PIPELINE_FRAMES.get(name, 20)
        torch.manual_seed(seed)
        if checkpoint is not None:
            seg = seg0
            camera, seg.instruments, clip, log = _procedure_stream(dataset, procedure, width, height, n + 1)
            stream_frames, n = clip, len(clip) - 1
        else:
            cfg = preset(MODEL_PRESETS, name, "model preset")
            camera, instruments, _, log = _scene_stream(width, height)
            seg = Segmenter(build_network(method, cfg), TrainConfig(method=method, model=cfg), instruments)
            rng = np.random.default_rng(seed)
            images = [rng.integers(0, 255, (height, width, 3), dtype=np.uint8) for _ in range(min(n, 8))]
            stream_frames = [(0.1 * k, images[k % len(images)]) for k in range(n + 1)]
        configs[name] = seg.config.model.model_dump(mode="json")
        t_first, image0 = stream_frames[0]
        prep = seg.prepare(image0, log.match(t_first, None), camera)
        net = seg.net
        with torch.inference_mode():
            net(prep.image, prep.render_input)
            t0 = time.perf_counter()
            for _ in range(max(3, n // 2)):
                net(prep.image, prep.render_input)
            network_only_fps = max(3, n // 2) / (time.perf_counter() - t0)
        open_loop = _timed_stream(seg, stream_frames, log, camera, n)
        results[name] = {"input_hw": list(seg.config.model.input_hw), "frames": n, **open_loop,
                         "network_only_fps": round(network_only_fps, 2),
                         "end_to_end_over_network_only": round(open_loop["fps"] / network_only_fps, 3)}
        if closed_loop and seg.uses_kinematics:
            seg.correct_kinematics()
            results[name]["closed_loop"] = _timed_stream(seg, stream_frames, log, camera, n)  # network twice + correction
            seg.corrector = None
    source = ({"checkpoint": str(checkpoint), "dataset": str(dataset), "procedure": procedure}
              if checkpoint is not None else {"scene": "two-arm scene, random images, random weights"})
    return {"benchmark": "pipeline", "camera": [width, height], "method": method, "load_avg_1m_start": load_start,
            "frames_from": source, "torch_threads": torch.get_num_threads(), "presets": results,
            "provenance": provenance(configs, seed)}


def rss_mb() -> float:
    """This process's resident set size in MB (Linux /proc; ru_maxrss elsewhere is the peak, not now)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_memory(preset_name: str = "cpu", frames: int = 2000, width: int = 1280, height: int = 960,
                 settle: int = 100, seed: int = 0) -> dict:
    """Resident memory over a long ``Segmenter.stream`` of the two-arm scene: after ``settle`` frames and at
    the end, and the growth between them (the target: < 50 MB over 2,000 frames)."""
    import numpy as np
    import torch

    from tipseg.config import MODEL_PRESETS, TrainConfig, preset
    from tipseg.inference.segmenter import Segmenter
    from tipseg.models import build_network
    from tipseg.provenance import provenance

    cfg = preset(MODEL_PRESETS, preset_name, "model preset")
    camera, instruments, _, log = _scene_stream(width, height)
    torch.manual_seed(seed)
    seg = Segmenter(build_network("vkgl", cfg), TrainConfig(method="vkgl", model=cfg), instruments)
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 255, (height, width, 3), dtype=np.uint8) for _ in range(4)]
    samples, t0 = [], time.perf_counter()
    for k, _ in enumerate(seg.stream(((0.1 * i, images[i % 4]) for i in range(frames)), log, camera)):
        if k + 1 == settle or (k + 1) % max(1, frames // 20) == 0 or k + 1 == frames:
            samples.append((k + 1, round(rss_mb(), 1)))
    at_settle = next(m for n, m in samples if n >= settle)
    return {"benchmark": "memory", "preset": preset_name, "frames": frames, "camera": [width, height],
            "rss_mb_after_settle": at_settle, "rss_mb_end": samples[-1][1],
            "growth_mb": round(samples[-1][1] - at_settle, 1), "samples": samples,
            "seconds": round(time.perf_counter() - t0, 1),
            "provenance": provenance(cfg.model_dump(mode="json"), seed)}


def degrade_segmentation(labels, rng, tip_drop: float = 0.2):
    """A label map made as wrong as a network's: eroded or dilated by a pixel (one or the other per frame),
    and ``tip_drop`` of the tip pixels removed on one side (a random direction), as a missed jaw is."""
    import cv2
    import numpy as np

    out = labels.copy()
    kernel = np.ones((3, 3), np.uint8)
    grow = rng.random() < 0.5
    for k in (1, 2, 3):
        m = (labels == k).astype(np.uint8)
        m2 = cv2.dilate(m, kernel) if grow else cv2.erode(m, kernel)
        out[(m2 == 0) & (m == 1)] = 0
        out[(m2 == 1) & (out == 0)] = k
    ys, xs = np.nonzero(out == 3)
    if len(xs):
        d = rng.normal(size=2)
        proj = xs * d[0] + ys * d[1]
        cut = proj >= np.quantile(proj, 1 - tip_drop)
        out[ys[cut], xs[cut]] = 0
    return out


DEFAULT_CORRECTION_DATASET = "data/small"


def default_dataset(path: str | Path = DEFAULT_CORRECTION_DATASET, preset: str = "small", seed: int = 0) -> Path:
    """The synthetic dataset at ``path``, generated there (``preset``, ``seed``) when it does not exist yet.

    A fresh clone holds no data (``data/`` is ignored by git): a benchmark that defaults to ``data/small``
    makes it on first use instead of failing, and later runs reuse it.
    """
    from tipseg.config import SYNTH_PRESETS
    from tipseg.synth.generator import generate

    path = Path(path)
    if not (path / "dataset.yaml").is_file():
        if path.exists() and any(path.iterdir()):
            raise TipsegError("exists but holds no dataset.yaml; pass --dataset or remove the folder", path)
        print(f"{path}: no dataset yet; synthesising the {preset!r} preset, seed {seed} (once)", file=sys.stderr)
        generate(path, SYNTH_PRESETS[preset].model_copy(update={"seed": seed}), overwrite=path.exists())
    return path


def bench_correction(dataset: str | None = None, procedures: tuple[str, ...] | None = None, frames: int = 7,
                     width: int = 1280, height: int = 960, segmentation: str = "degraded", seed: int = 0,
                     config=None) -> dict:
    """Kinematics correction on a fixed set: ``frames`` evenly spaced frames of each procedure (default: the
    first three), the camera scaled to ``width x height``.

    Per frame, as in a stream (:class:`tipseg.correction.StreamCorrector`, frames in time order): fit the
    correction to the segmentation (``labels``, or ``degraded`` labels: :func:`degrade_segmentation`), then
    re-render R at ``width x height`` (decimation 10, s = 2). ``latency_ms``: that fit + re-render, wall
    clock, after one untimed warm-up frame per procedure (mesh decimation is cached per instrument);
    ``corrections_per_s`` = 1 / its mean. The rendered tip IoU and the median per-arm tip offset
    against the labels are measured at the dataset's own size (640x480 for ``small``), before and after.
    """
    import cv2
    import numpy as np

    from tipseg.config import CorrectionConfig, RenderConfig
    from tipseg.correction import StreamCorrector, tip_iou, tip_offsets
    from tipseg.data import read_dataset
    from tipseg.errors import TipsegError
    from tipseg.instruments import load_instrument
    from tipseg.provenance import provenance
    from tipseg.render import KinematicsRenderer

    if segmentation not in ("labels", "degraded"):
        raise TipsegError(f"unknown segmentation {segmentation!r}; choose labels or degraded")
    cfg = config or CorrectionConfig()
    ds = read_dataset(default_dataset() if dataset is None else dataset)
    from tipseg.data.splits import check_procedures

    names = check_procedures(ds, procedures) if procedures else list(ds.procedures)[:3]
    instruments = {t: load_instrument(s, ds.root) for t, s in ds.instruments.items()}
    fast, exact = KinematicsRenderer(RenderConfig()), KinematicsRenderer(RenderConfig(decimation=10, scale=1))
    rng = np.random.default_rng(seed)

    def correct(corrector, big, fr, seg):
        """The timed step: fit the correction to ``seg`` (resized to ``big``) and re-render R at ``big``."""
        seg_big = cv2.resize(seg, (big.width, big.height), interpolation=cv2.INTER_NEAREST)
        t = time.perf_counter()
        fixed = corrector.correct(big, fr.kinematics, seg_big).correction.apply(fr.kinematics)
        fast.render_frame(big, fixed, instruments)
        return fixed, time.perf_counter() - t

    # one untimed step first: each instrument's decimated meshes are built once and cached, so the steady
    # state of a stream is what is timed
    for name in names:
        proc = ds.procedures[name]
        fr = proc.load_frame(0, load_right=False)
        correct(StreamCorrector(instruments, cfg), proc.camera_left.scaled(width / proc.camera_left.width), fr, fr.labels)
    rows = []
    for name in names:
        proc = ds.procedures[name]
        cam = proc.camera_left
        big = cam.scaled(width / cam.width)
        corrector = StreamCorrector(instruments, cfg)
        for i in np.linspace(0, len(proc.frames) - 1, frames).round().astype(int):
            fr = proc.load_frame(int(i), load_right=False)
            seg = fr.labels if segmentation == "labels" else degrade_segmentation(fr.labels, rng)
            fixed, latency = correct(corrector, big, fr, seg)
            before, after = exact.render_frame(cam, fr.kinematics, instruments), exact.render_frame(cam, fixed, instruments)
            ob = tip_offsets(before.labels, before.arm_ids, fr.labels, fr.instances)
            oa = tip_offsets(after.labels, after.arm_ids, fr.labels, fr.instances)
            rows.append({"procedure": name, "frame": int(i), "latency_ms": 1000 * latency,
                         "tip_iou_before": tip_iou(before.labels, fr.labels), "tip_iou_after": tip_iou(after.labels, fr.labels),
                         "offset_before": float(np.median(list(ob.values()))) if ob else math.nan,
                         "offset_after": float(np.median(list(oa.values()))) if oa else math.nan})

    def summary(rs):
        lat = np.array([r["latency_ms"] for r in rs])
        return {"frames": len(rs),
                "tip_iou_before": round(float(np.mean([r["tip_iou_before"] for r in rs])), 3),
                "tip_iou_after": round(float(np.mean([r["tip_iou_after"] for r in rs])), 3),
                "tip_offset_px_before_median": round(float(np.nanmedian([r["offset_before"] for r in rs])), 2),
                "tip_offset_px_after_median": round(float(np.nanmedian([r["offset_after"] for r in rs])), 2),
                "latency_ms_p50": round(float(np.percentile(lat, 50)), 1),
                "latency_ms_p95": round(float(np.percentile(lat, 95)), 1),
                "corrections_per_s": round(float(1000 / lat.mean()), 2)}

    return {"benchmark": "correction", "dataset": str(ds.root), "segmentation": segmentation,
            "camera": f"{width}x{height}", "evaluated_at": f"{ds.procedures[names[0]].camera_left.width}x"
            f"{ds.procedures[names[0]].camera_left.height}", **summary(rows),
            "per_procedure": {n: summary([r for r in rows if r["procedure"] == n]) for n in names},
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "provenance": provenance(cfg.model_dump(mode="json"), seed)}
