"""Leave-one-procedure-out folds and the training procedures' validation frames.

A fold holds one procedure out for testing and trains on all the others (the paper's protocol; the
procedure is the unit of domain shift). Inside the training procedures, the last ``val_fraction`` of
each procedure's frames in time (at least one frame when the fraction is > 0) are the validation set
that picks the "best" checkpoint: contiguous in time, so they share less with the training frames than
a random draw would, and never from the test procedure.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from tipseg.data.format import Dataset
from tipseg.errors import TipsegError

FrameRef = tuple[str, int]
"""(procedure name, frame index) of one frame."""


class Fold(NamedTuple):
    test: str
    train: tuple[str, ...]


def check_procedures(dataset: Dataset, names, where=None) -> list[str]:
    """The names, each checked to be a procedure of the dataset (one readable error otherwise)."""
    names = list(names)
    for n in names:
        if n not in dataset.procedures:
            raise TipsegError(f"no procedure {n!r}; the dataset has {', '.join(dataset.procedures)}",
                              where or f"{dataset.root}/dataset.yaml")
    return names


def lopo_folds(dataset: Dataset) -> list[Fold]:
    """One fold per procedure, in dataset.yaml order; needs at least two procedures."""
    names = list(dataset.procedures)
    if len(names) < 2:
        raise TipsegError(f"leave-one-procedure-out needs at least 2 procedures; the dataset has {len(names)}",
                          f"{dataset.root}/dataset.yaml")
    return [Fold(t, tuple(n for n in names if n != t)) for t in names]


def train_val_split(dataset: Dataset, procedures, val_fraction: float) -> tuple[list[FrameRef], list[FrameRef]]:
    """(training frames, validation frames) of the training procedures."""
    train, val = [], []
    for p in procedures:
        n = len(dataset.procedures[p].frames)
        k = 0 if val_fraction <= 0 or n < 2 else max(1, math.floor(n * val_fraction))
        train += [(p, i) for i in range(n - k)]
        val += [(p, i) for i in range(n - k, n)]
    if not train:
        raise TipsegError("no training frames in the training procedures", f"{dataset.root}/dataset.yaml")
    return train, val
