"""``tipseg bench synth`` (issue 3): generation speed, kinematics-vs-label agreement, look statistics."""

from __future__ import annotations

import os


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
