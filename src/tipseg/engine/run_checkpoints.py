"""``best.ckpt`` and ``last.ckpt`` of a run, each written whole at the end of every epoch.

Lightning's ``ModelCheckpoint(save_last=True)`` (2.6) writes ``last.ckpt`` only when ``best.ckpt``
improves, so in a run whose validation score stays flat both files held epoch 0 long after training
ended, and ``--resume`` repeated epochs. :class:`RunCheckpoints` instead writes ``last.ckpt`` at the end
of every epoch (after validation) and ``best.ckpt`` when the monitored score improves (or, with no
validation, every epoch), each through a temporary file and :func:`os.replace` so that a kill leaves the
previous file whole. Its state (best score and epoch, last epoch) travels in the checkpoint, so a resumed
run keeps ranking against the score it had.
"""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path

from lightning.pytorch.callbacks import Checkpoint

from tipseg.atomic import temporary_name


class RunCheckpoints(Checkpoint):
    def __init__(self, folder: str | Path, monitor: str | None = None):
        self.folder = Path(folder)
        self.monitor = monitor
        self.best_score: float | None = None
        self.best_epoch: int | None = None
        self.last_epoch: int | None = None

    @property
    def best(self) -> Path:
        return self.folder / "best.ckpt"

    @property
    def last(self) -> Path:
        return self.folder / "last.ckpt"

    def _save(self, trainer, path: Path) -> None:
        tmp = temporary_name(path)
        try:
            trainer.save_checkpoint(tmp)
            if trainer.is_global_zero:
                os.replace(tmp, path)
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking:
            return
        epoch = trainer.current_epoch
        score = None
        if self.monitor is not None and self.monitor in trainer.callback_metrics:
            score = float(trainer.callback_metrics[self.monitor])
        improved = self.monitor is None or (score is not None and not math.isnan(score)
                                            and (self.best_score is None or score > self.best_score))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.last_epoch = epoch
        if improved:
            self.best_score, self.best_epoch = score, epoch
            self._save(trainer, self.best)
        self._save(trainer, self.last)

    def state_dict(self) -> dict:
        return {"monitor": self.monitor, "best_score": self.best_score, "best_epoch": self.best_epoch,
                "last_epoch": self.last_epoch}

    def load_state_dict(self, state: dict) -> None:
        self.best_score = state.get("best_score")
        self.best_epoch = state.get("best_epoch")
        self.last_epoch = state.get("last_epoch")


def saved_epoch(path: str | Path) -> int | None:
    """The (0-based) epoch whose end a run checkpoint holds, or None when it records none.

    Read with ``weights_only=True`` (nothing in the file runs); call it after
    :func:`tipseg.engine.checkpoint.load_checkpoint` accepted the file.
    """
    import torch

    raw = torch.load(Path(path), map_location="cpu", weights_only=True)
    epoch = raw.get("epoch") if isinstance(raw, dict) else None
    return int(epoch) if isinstance(epoch, int) else None
