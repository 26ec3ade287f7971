"""`tipseg bench synth --dataset DS` records DS's own generator config, not the preset's."""

from __future__ import annotations

import json

import numpy as np

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data import DatasetWriter
from tipseg.geometry import default_endoscope_camera
from tipseg.synth import agreement, domain_shift, stats
from tipseg.synth.generator import generate


def _no_measurements(monkeypatch):
    """The measurements themselves are tested elsewhere; here only what the result says it measured."""
    monkeypatch.setattr(agreement, "dataset_agreement", lambda root, frames=None: {})
    monkeypatch.setattr(stats, "dataset_statistics", lambda root, frames=10: {})
    monkeypatch.setattr(domain_shift, "leave_one_procedure_out", lambda root: {})


def test_bench_synth_dataset_records_the_datasets_own_config(tmp_path, monkeypatch, tipseg_main):
    cfg = load_config(SynthConfig, SYNTH_PRESETS["tiny"].model_dump()
                      | {"procedures": ["cadaver_tme"], "frames_per_procedure": 1, "workers": 1, "seed": 7})
    generate(tmp_path / "ds", cfg, progress=False)
    _no_measurements(monkeypatch)
    code, out, err = tipseg_main("bench", "synth", "--dataset", str(tmp_path / "ds"), "--json")
    assert code == 0, err
    res = json.loads(out)
    assert res["preset"] is None and res["dataset"] == str(tmp_path / "ds")
    assert res["provenance"]["config"] == cfg.model_dump(mode="json") and res["provenance"]["seed"] == 7
    assert res["dataset_provenance"]["seed"] == 7 and res["dataset_provenance"]["time_utc"]


def test_bench_synth_dataset_not_made_by_synth_records_no_config(tmp_path, monkeypatch):
    from tipseg.bench.synth import bench_synth

    with DatasetWriter(tmp_path / "ds", "images", instruments={}) as dw:
        dw.procedure("p1", default_endoscope_camera(64, 48, 70.0), image_only=True).add_frame(
            0, 0.0, np.zeros((48, 64, 3), np.uint8))
    _no_measurements(monkeypatch)
    res = bench_synth("small", str(tmp_path / "ds"))
    assert res["preset"] is None and res["dataset_provenance"] is None
    assert res["provenance"]["config"] is None and res["provenance"]["seed"] is None
