"""``tipseg train``: train one network on some procedures of a dataset with Lightning.

The run folder::

    <out>/checkpoints/best.ckpt   highest validation tip Dice (training procedures' last frames; with no
                                  validation frames, the latest epoch)
    <out>/checkpoints/last.ckpt   end of the latest epoch, written every epoch (``--resume`` continues from it)
    <out>/logs/csv/metrics.csv    Lightning's CSV log; <out>/logs/tb/ TensorBoard events
    <out>/curves.csv              per epoch: train loss, its terms, validation tip Dice, learning rate
    <out>/train.json              config, preset, procedures, seed, wall time, provenance

Seeded (``lightning.seed_everything``) and deterministic on CPU (``torch.use_deterministic_algorithms``);
every epoch's order and augmentations and every step's dropout are drawn from seeds of (seed, epoch) and
(seed, step), and both checkpoints are written whole at the end of every epoch
(:mod:`tipseg.engine.run_checkpoints`), so a run killed at any point and resumed ends with the same weights
as one that was never interrupted (on CPU; tests/test_resume.py). A finished run is not trained again.
bf16 autocast on CUDA, and multi-GPU / multi-node through Lightning's DDP (``devices``, ``num_nodes``,
``strategy``; docs/training.md says how to launch on a cluster).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

from tipseg.atomic import atomic_open, write_json_atomic
from tipseg.config import TrainConfig
from tipseg.data.fingerprint import generator_version
from tipseg.data.format import require_kinematics
from tipseg.errors import TipsegError
from tipseg.models.registry import IMAGE_ONLY_LABELS, uses_kinematics


class TrainResult(NamedTuple):
    out: Path
    best: Path
    last: Path
    seconds: float
    epochs: int
    best_val_tip_dice: float | None
    best_epoch: int | None = None  #: the 0-based epoch whose end best.ckpt holds
    last_epoch: int | None = None  #: the 0-based epoch whose end last.ckpt holds
    already_finished: bool = False  #: ``--resume`` of a run that had ended: nothing was trained

    def checkpoint_line(self) -> str:
        """Which epoch each checkpoint holds, in words (the last line of ``tipseg train``)."""
        def ep(e):
            return "no epoch" if e is None else f"epoch {e + 1}"
        score = "" if self.best_val_tip_dice is None else f", validation tip Dice {self.best_val_tip_dice}"
        return f"best.ckpt holds {ep(self.best_epoch)}{score}; last.ckpt holds {ep(self.last_epoch)} of {self.epochs}"


def _precision(accelerator: str) -> str:
    import torch

    on_gpu = accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())
    return "bf16-mixed" if on_gpu else "32-true"


def check_run_folder(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise TipsegError("exists and is a file; --out must be a folder for the run", out)
    if not resume and (out / "checkpoints" / "last.ckpt").exists():
        raise TipsegError("already holds a training run; pass --resume to continue it or choose another --out", out)


def check_resumable(last: Path, cfg: TrainConfig):
    """A run is resumed only with the config it was started with; returns its last checkpoint."""
    from tipseg.engine.checkpoint import load_checkpoint

    ckpt = load_checkpoint(last)
    old = ckpt.config
    if old.model_dump(mode="json") != cfg.model_dump(mode="json"):
        diff = sorted(k for k, v in cfg.model_dump(mode="json").items() if old.model_dump(mode="json").get(k) != v)
        raise TipsegError(f"cannot resume: the run was started with another config (differs in {', '.join(diff)}); "
                          "choose another --out", last)
    return ckpt


def make_loaders(dataset, procedures, cfg: TrainConfig, cache_dir=None, progress=None, start_epoch: int = 0):
    """(train loader, validation loader or None) over letterboxed frames with cached renders.

    The training order is :class:`tipseg.data.sampler.EpochSampler`'s, starting at ``start_epoch``
    (Lightning sets later epochs); workers are not persistent, so each epoch's workers start from seeds
    of that epoch and a resumed run draws what the uninterrupted one drew."""
    from torch.utils.data import DataLoader

    from tipseg.data.augment import JointAugment
    from tipseg.data.render_cache import RenderCache
    from tipseg.data.sampler import EpochSampler
    from tipseg.data.splits import train_val_split
    from tipseg.data.torch_dataset import FrameSet

    train_refs, val_refs = train_val_split(dataset, procedures, cfg.val_fraction)
    renders = None
    if uses_kinematics(cfg.method, cfg.model):  # image-only methods never read R
        renders = RenderCache(dataset, cfg.render, cache_dir)
        renders.fill(train_refs + val_refs, progress)
    hw = cfg.model.input_hw
    bs = cfg.model.batch_size
    rerender = None
    if renders is not None and (cfg.model.kin_augment > 0 or cfg.model.kin_corrected > 0):
        from tipseg.engine.kinematics_augment import KinematicsErrorAugment, LabelCorrected

        corrected = LabelCorrected(renders) if cfg.model.kin_corrected > 0 else None
        rerender = KinematicsErrorAugment(renders, cfg.model.kin_augment, corrected=corrected,
                                          corrected_share=cfg.model.kin_corrected)
    train_set = FrameSet(dataset, train_refs, hw, renders, JointAugment(cfg.augment), rerender=rerender)
    kw = {"num_workers": cfg.num_workers}
    sampler = EpochSampler(len(train_set), cfg.seed, start_epoch)
    train_loader = DataLoader(train_set, batch_size=bs, sampler=sampler, drop_last=len(train_set) > bs, **kw)
    val_loader = None
    if val_refs:
        val_loader = DataLoader(FrameSet(dataset, val_refs, hw, renders), batch_size=bs, shuffle=False, **kw)
    return train_loader, val_loader


def _keep_csv_log(folder: Path) -> None:
    """Lightning's CSVLogger starts metrics.csv afresh on resume: keep the earlier part beside it."""
    log = folder / "metrics.csv"
    if log.is_file():
        n = len(list(folder.glob("metrics.part*.csv")))
        log.rename(folder / f"metrics.part{n:02d}.csv")


def write_curves(metrics_csv: Path, out: Path) -> Path | None:
    """Merge Lightning's per-epoch CSV rows (and those of earlier, resumed parts) into one row per epoch."""
    parts = sorted(metrics_csv.parent.glob("metrics.part*.csv")) + [metrics_csv]
    if not any(p.is_file() for p in parts):
        return None
    keys = ("train/loss", "train/seg", "train/nc", "train/ds", "val/tip_dice", "lr")
    epochs: dict[int, dict] = {}
    for part in (p for p in parts if p.is_file()):
        with part.open() as f:
            for row in csv.DictReader(f):
                if row.get("epoch") in (None, ""):
                    continue
                e = epochs.setdefault(int(row["epoch"]), {})
                for k in keys:
                    if row.get(k) not in (None, ""):
                        e[k] = float(row[k])
    path = out / "curves.csv"
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", *[k.replace("/", "_") for k in keys]])
        for e in sorted(epochs):
            w.writerow([e, *[("" if k not in epochs[e] else f"{epochs[e][k]:.5g}") for k in keys]])
    return path


def train(dataset, procedures, out, cfg: TrainConfig, preset: str = "custom", *, resume: bool = False,
          devices: int | str = 1, num_nodes: int = 1, accelerator: str = "auto", strategy: str = "auto",
          cache_dir=None, progress: bool | None = None, limit_train_batches: float | None = None) -> TrainResult:
    """Train ``cfg`` on ``procedures`` of ``dataset`` (a path or a read :class:`tipseg.data.Dataset`)."""
    import lightning as L
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    from tipseg.data import read_dataset
    from tipseg.data.splits import check_procedures
    from tipseg.engine.module import SegmentationModule
    from tipseg.engine.run_checkpoints import RunCheckpoints
    from tipseg.provenance import provenance

    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    procedures = check_procedures(ds, procedures)
    if not procedures:
        raise TipsegError("no training procedures given", f"{ds.root}/dataset.yaml")
    out = Path(out)
    check_run_folder(out, resume)
    last = out / "checkpoints" / "last.ckpt"
    ckpt_path = None
    start_epoch = 0
    if resume and last.exists():
        done = check_resumable(last, cfg).epoch
        if done is not None and done + 1 >= cfg.model.epochs:
            return finished_result(out, cfg, done)
        start_epoch = 0 if done is None else done + 1
        ckpt_path = str(last)
        _keep_csv_log(out / "logs" / "csv")
    if uses_kinematics(cfg.method, cfg.model):
        require_kinematics(ds, procedures, f"method {cfg.label}", IMAGE_ONLY_LABELS)
        if not ds.instruments:
            raise TipsegError(f"method {cfg.label} needs kinematics and instrument models; the dataset has none",
                              f"{ds.root}/dataset.yaml")
    out.mkdir(parents=True, exist_ok=True)
    progress = sys.stderr.isatty() if progress is None else progress

    L.seed_everything(cfg.seed, workers=True, verbose=False)
    train_loader, val_loader = make_loaders(ds, procedures, cfg, cache_dir, progress, start_epoch)
    module = SegmentationModule(cfg.model_dump(mode="json"), preset)
    checkpoint = RunCheckpoints(out / "checkpoints", "val/tip_dice" if val_loader is not None else None)
    precision = _precision(accelerator)
    trainer = L.Trainer(
        max_epochs=cfg.model.epochs, accelerator=accelerator, devices=devices, num_nodes=num_nodes,
        strategy=strategy, precision=precision, deterministic=True if precision == "32-true" else "warn",
        callbacks=[checkpoint],
        logger=[CSVLogger(out / "logs", name="", version="csv"), TensorBoardLogger(out / "logs", name="", version="tb")],
        enable_progress_bar=progress, enable_model_summary=False, num_sanity_val_steps=0,
        log_every_n_steps=1, limit_train_batches=limit_train_batches, default_root_dir=out,
    )
    t0 = time.perf_counter()
    trainer.fit(module, train_loader, val_loader, ckpt_path=ckpt_path)
    seconds = time.perf_counter() - t0
    best = checkpoint.best if checkpoint.best.is_file() else last
    score = checkpoint.best_score
    best_val = None if score is None else round(float(score), 4)
    if trainer.is_global_zero:
        write_curves(out / "logs" / "csv" / "metrics.csv", out)
        record = {
            "preset": preset, "method": cfg.method, "label": cfg.label, "procedures": procedures,
            "dataset": str(ds.root), "generator_version": generator_version(ds), "train_frames": len(train_loader.dataset),
            "val_frames": 0 if val_loader is None else len(val_loader.dataset), "epochs": trainer.current_epoch,
            "seconds": round(seconds, 1), "best_val_tip_dice": best_val, "precision": precision,
            "best_epoch": checkpoint.best_epoch, "last_epoch": checkpoint.last_epoch, "started_at_epoch": start_epoch,
            "devices": trainer.world_size, "provenance": provenance(cfg.model_dump(mode="json"), cfg.seed),
        }
        write_json_atomic(out / "train.json", record)
    return TrainResult(out, best, last, seconds, trainer.current_epoch, best_val, checkpoint.best_epoch,
                       checkpoint.last_epoch)


def finished_result(out: Path, cfg: TrainConfig, last_epoch: int) -> TrainResult:
    """The result of a run whose last.ckpt already holds its final epoch ``last_epoch``: nothing is trained again."""
    from tipseg.engine.run_checkpoints import saved_epoch

    ckpts = out / "checkpoints"
    best, last = ckpts / "best.ckpt", ckpts / "last.ckpt"
    record = {}
    if (out / "train.json").is_file():
        try:
            record = json.loads((out / "train.json").read_text())
        except (OSError, ValueError):
            record = {}
    best_epoch = saved_epoch(best) if best.is_file() else None
    return TrainResult(out, best if best.is_file() else last, last, 0.0, cfg.model.epochs,
                       record.get("best_val_tip_dice"), best_epoch, last_epoch, already_finished=True)
