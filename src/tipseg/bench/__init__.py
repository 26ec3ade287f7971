"""Benchmarks behind ``tipseg bench <what> --json``, one module per benchmark; each returns one JSON-ready dict.

Timings are wall-clock medians of several runs after warm-up, taken on whatever machine runs them;
every result carries :func:`tipseg.provenance.provenance` (config, seed, commit, machine).
"""

from tipseg.bench.correction import bench_correction, default_dataset, degrade_segmentation
from tipseg.bench.domain_gap import bench_domain_gap
from tipseg.bench.memory import bench_memory
from tipseg.bench.model import bench_model
from tipseg.bench.pipeline import bench_pipeline
from tipseg.bench.render import bench_render
from tipseg.bench.sim_to_real import bench_sim_to_real
from tipseg.bench.synth import bench_synth

__all__ = ["bench_correction", "bench_domain_gap", "bench_memory", "bench_model", "bench_pipeline", "bench_render",
           "bench_sim_to_real", "bench_synth", "default_dataset", "degrade_segmentation"]
