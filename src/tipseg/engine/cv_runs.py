"""The runs of ``tipseg cv``: who a run is, which process trains a fold, one fold trained, the finished folds read.

A :class:`Run` is one (method, variant, seed) config on one dataset; its ``run_id`` hashes the whole
training config, the preset and the dataset's fingerprint, and its ``comparison_key`` the same but for
what may differ between the runs of one table (method, variant, seed). A fold is claimed with a lock
file (:func:`claim_fold`, :mod:`tipseg.lockfile`) before it is trained (:func:`run_fold`), whose
``metrics.json``, written last, marks it done; :func:`collect` and :func:`collect_curves` read every
finished fold of a comparison back (:func:`runs_of`: its runs). The folder layout is in :mod:`tipseg.engine.cross_validation`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tipseg.atomic import write_json_atomic
from tipseg.config import BASELINE_MODIFIERS, VARIANT_MODIFIERS, TrainConfig, load_config, split_variant
from tipseg.data.format import Dataset
from tipseg.data.render_cache import RenderCache
from tipseg.engine import evaluate  # as a module: tests replace its functions (measure_fps) for one call
from tipseg.engine.checkpoint import build_from_checkpoint, load_checkpoint
from tipseg.engine.train import train
from tipseg.errors import TipsegError
from tipseg.lockfile import Holder, acquire, release
from tipseg.models import count_parameters
from tipseg.models.registry import ABLATION_LADDER, EXTRA_LABELS, METHODS, OURS, uses_kinematics
from tipseg.provenance import provenance

_SPEC = re.compile(r"^(?P<method>[a-z0-9]+)(\[(?P<variant>[a-z+]+)\])?$")
_COMPARED = ("method", "seed")  # fields that may differ between the runs of one table
_MODEL_COMPARED = ("variant", *(name for name, _ in VARIANT_MODIFIERS.values()))


def parse_method(spec: str, base: TrainConfig) -> TrainConfig:
    """``unet`` | ``vkgl`` | ``vkgl[vis+gcn]`` | ``vkgl[full+skips+kinaug]`` | ``colleoni[kinaug]`` -> the run's
    config (modifiers: :data:`tipseg.config.VARIANT_MODIFIERS`; a baseline that takes R accepts those of
    :data:`tipseg.config.BASELINE_MODIFIERS`)."""
    m = _SPEC.match(spec.strip())
    if not m or m["method"] not in METHODS:
        variants = ", ".join(lab for lab in (*ABLATION_LADDER, *EXTRA_LABELS) if lab != OURS and lab.startswith(OURS))
        raise TipsegError(f"unknown method {spec!r}; choose from {', '.join(METHODS)} ({OURS} also as {variants}; "
                          f"colleoni also as colleoni[kinaug])")
    model = base.model.model_dump()
    variant = m["variant"]
    if variant is not None:
        if m["method"] != OURS:
            mods = variant.split("+")
            if not METHODS[m["method"]].takes_render or any(t not in BASELINE_MODIFIERS for t in mods):
                raise TipsegError(f"{spec!r}: only {OURS} has variants; a baseline that takes R accepts the modifiers "
                                  f"{', '.join(BASELINE_MODIFIERS)} (e.g. colleoni[kinaug])")
            model |= dict(VARIANT_MODIFIERS[t] for t in mods)
            model["variant"] = "full"
        else:
            variant, fields = split_variant(variant)
            model |= fields
            model["variant"] = variant
    else:
        model["variant"] = "full"
    data = base.model_dump() | {"method": m["method"], "model": model}
    return load_config(TrainConfig, data, f"method {spec!r}")


def _config_dict(cfg: TrainConfig) -> dict:
    """The config as hashed: fields left at their default are omitted, so a field added later (with a
    default) does not orphan finished runs; every preset value that differs from a default is kept."""
    return cfg.model_dump(mode="json", exclude_defaults=True)


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:10]


def comparison_key(cfg: TrainConfig, preset: str, fingerprint: str) -> str:
    """Hash of the config but its method, variant and seed, the preset and the dataset: the runs of one table."""
    d = _config_dict(cfg)
    for k in _COMPARED:
        d.pop(k, None)
    for k in _MODEL_COMPARED:
        d.get("model", {}).pop(k, None)
    return _hash({"config": d, "preset": preset, "dataset": fingerprint})


@dataclass
class Run:
    """One method's config (variant and seed included) on one dataset, under one preset."""

    cfg: TrainConfig
    preset: str
    fingerprint: str
    generator_version: str | None = None

    @property
    def run_id(self) -> str:
        """``<label>-seed<seed>-<hash>``: the folder name under ``out/runs``."""
        h = _hash({"config": _config_dict(self.cfg), "preset": self.preset, "dataset": self.fingerprint})
        safe = self.cfg.label.replace("[", "-").replace("]", "").replace("+", "_")
        return f"{safe}-seed{self.cfg.seed}-{h}"

    def record(self) -> dict:
        """run.json's dict."""
        return {"label": self.cfg.label, "method": self.cfg.method, "seed": self.cfg.seed, "preset": self.preset,
                "dataset_fingerprint": self.fingerprint, "generator_version": self.generator_version,
                "comparison_key": comparison_key(self.cfg, self.preset, self.fingerprint),
                "config": self.cfg.model_dump(mode="json")}


def claim_fold(fdir: Path, log=print) -> Holder | None:
    """Take the fold for this process (``fdir/.lock``, see :mod:`tipseg.lockfile`): None when taken, else
    the :class:`~tipseg.lockfile.Holder` that keeps it (a live process of this host, or one of another host).

    Lets several ``tipseg cv`` processes (cluster jobs, or two on one machine) share one ``--out``: each
    fold is trained by one of them; a lock left by a process that died (or whose pid now names another
    process) is taken over with a message; a lock of another host is respected."""
    def told(stale) -> None:
        log(f"[lock] {fdir / '.lock'}: taking over a stale lock ({stale.describe() if stale.record else 'no holder'}: "
            f"{stale.why})")

    fdir.mkdir(parents=True, exist_ok=True)
    return acquire(fdir / ".lock", told, reentrant=True)


def release_fold(fdir: Path) -> None:
    """Give the fold's lock back (:func:`claim_fold`)."""
    release(fdir / ".lock")


def run_fold(run: Run, ds: Dataset, fold, folder: Path, cache_dir=None, progress=None, log=print,
             limit_train_batches=None) -> dict:
    """Train on ``fold.train``, score ``fold.test`` with and without test-time BN; returns metrics.json's dict."""
    t0 = time.perf_counter()
    res = train(ds, fold.train, folder, run.cfg, run.preset, resume=True, cache_dir=cache_dir, progress=progress,
                limit_train_batches=limit_train_batches)
    ckpt = load_checkpoint(res.best)
    net = build_from_checkpoint(ckpt)
    renders = RenderCache(ds, run.cfg.render, cache_dir) if uses_kinematics(run.cfg.method, run.cfg.model) else None
    modes = {}
    for mode in dict.fromkeys((run.cfg.test_time, "none")):
        rows, summary = evaluate.evaluate_network(
            net, run.cfg, ds, fold.test, renders, mode,
            predictions_dir=folder / "predictions" if mode == run.cfg.test_time else None)
        evaluate.write_rows(folder / f"per_image_tt-{mode}.csv", rows)
        modes[mode] = summary
    fps = evaluate.measure_fps(net, run.cfg.model.input_hw)
    metrics = {
        "label": run.cfg.label, "method": run.cfg.method, "seed": run.cfg.seed, "fold": fold.test,
        "train_procedures": list(fold.train), "test_time": run.cfg.test_time, "modes": modes,
        "params_m": round(count_parameters(net) / 1e6, 3), "fps": fps, "input_hw": list(run.cfg.model.input_hw),
        "train_seconds": round(res.seconds, 1), "epochs": res.epochs, "best_val_tip_dice": res.best_val_tip_dice,
        "checkpoint": res.best.name, "wall_seconds": round(time.perf_counter() - t0, 1),
        "provenance": provenance(run.cfg.model_dump(mode="json"), run.cfg.seed, diff_dir=folder) | {"preset": run.preset},
    }
    write_json_atomic(folder / "metrics.json", metrics)  # last, whole: its presence means "fold done"
    if res.last.is_file() and res.last != res.best:
        res.last.unlink()  # only needed to resume; best.ckpt stays for evaluation and robustness
    return metrics


def runs_of(out: Path, key: str) -> Iterator[tuple[dict, Path]]:
    """(run.json's dict, run folder) of every run in ``out/runs`` with comparison ``key``, in name order."""
    for run_json in sorted((out / "runs").glob("*/run.json")):
        rec = json.loads(run_json.read_text())
        if rec.get("comparison_key") == key:
            yield rec, run_json.parent


def collect(out: Path, key: str, test_time: str | None = None) -> tuple[list[dict], dict, list[str]]:
    """(per-image rows, per-label info, run ids) of every finished fold in ``out/runs`` with comparison ``key``."""
    rows, info, ids = [], {}, []
    for _, run_dir in runs_of(out, key):
        folds = sorted(run_dir.glob("*/metrics.json"))
        if folds:
            ids.append(run_dir.name)
        for mj in folds:
            m = json.loads(mj.read_text())
            mode = test_time or m["test_time"]
            csv_path = mj.parent / f"per_image_tt-{mode}.csv"
            if csv_path.is_file():
                rows += evaluate.read_rows(csv_path)
            i = info.setdefault(m["label"], {"method": m["method"], "params_m": m["params_m"], "fps": []})
            i["fps"].append(m["fps"])
    for i in info.values():
        i["fps"] = round(sum(i["fps"]) / len(i["fps"]), 1)
    return rows, info, ids


def collect_curves(out: Path, key: str) -> dict[str, list[list[dict]]]:
    """Per label: the learning curve (``curves.csv`` rows) of each finished fold and seed with comparison ``key``."""
    curves: dict[str, list[list[dict]]] = {}
    for _, run_dir in runs_of(out, key):
        for mj in sorted(run_dir.glob("*/metrics.json")):
            path = mj.parent / "curves.csv"
            if path.is_file():
                with path.open(newline="") as f:
                    curves.setdefault(json.loads(mj.read_text())["label"], []).append(list(csv.DictReader(f)))
    return curves
