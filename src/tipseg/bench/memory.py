"""``tipseg bench memory``: resident memory over a long prediction stream."""

from __future__ import annotations

import time

from tipseg.bench.streams import scene_stream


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
    camera, instruments, _, log = scene_stream(width, height)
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
