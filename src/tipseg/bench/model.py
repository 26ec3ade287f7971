"""``tipseg bench model`` (issue 4): parameters, inference latency, training-step time."""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable

from tipseg.bench.timing import times_ms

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
                times = times_ms(lambda m=model, x=image, r=render: m(x, r), warmup, runs)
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
    return times_ms(lambda: train_step(*batch), 2, steps)


def _simulated_fold(cfg, seed: int, test_frames: int = 40) -> dict:
    """Wall time of one fold: ``cfg.epochs`` shuffled epochs over 160 random frames, then ``test_frames``
    of them (at most 160) predicted in batches of ``cfg.batch_size``."""
    import torch

    if not 0 <= test_frames <= FOLD_TRAIN_FRAMES:
        raise ValueError(f"test_frames must be 0..{FOLD_TRAIN_FRAMES} (the frames simulated), not {test_frames}")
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
        j = min(i + cfg.batch_size, test_frames)
        predict(images[i:j], renders[i:j])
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
