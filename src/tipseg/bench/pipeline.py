"""``tipseg bench pipeline`` (issue 8): kinematics -> R -> network -> labels at the camera's size, per frame."""

from __future__ import annotations

import os
import time

from tipseg.bench.streams import procedure_stream, scene_stream

PIPELINE_FRAMES = {"paper": 4, "cpu": 60, "realtime": 60, "tiny": 20}
"""Frames streamed per preset (the paper preset costs seconds per frame on a CPU)."""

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
            camera, instruments, clip, log = procedure_stream(dataset, procedure, width, height, n + 1)
            seg = Segmenter.from_checkpoint(checkpoint, instruments=instruments)
            stream_frames, n = clip, len(clip) - 1
        else:
            cfg = preset(MODEL_PRESETS, name, "model preset")
            camera, instruments, _, log = scene_stream(width, height)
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
            seg.loop = None  # the loop open again
    source = ({"checkpoint": str(checkpoint), "dataset": str(dataset), "procedure": procedure}
              if checkpoint is not None else {"scene": "two-arm scene, random images, random weights"})
    return {"benchmark": "pipeline", "camera": [width, height], "method": method, "load_avg_1m_start": load_start,
            "frames_from": source, "torch_threads": torch.get_num_threads(), "presets": results,
            "provenance": provenance(configs, seed)}
