"""Leave-one-procedure-out folds and the training procedures' validation frames.

A fold holds one procedure out for testing and trains on all the others (the paper's protocol; the
procedure is the unit of domain shift). Inside the training procedures, the last ``val_fraction`` of
each procedure's frames in time (at least one frame when the fraction is > 0) are the validation set
that picks the "best" checkpoint: contiguous in time, so they share less with the training frames than
a random draw would, and never from the test procedure.

:func:`domain_gap_split` holds the frames of ``tipseg bench domain-gap``: for a procedure P, a LOPO arm
and an in-distribution arm of the same size, scored on the same test frames of P (the last stretch of its
video), the in-distribution arm's frames of P taken from an early stretch well apart from them.
:func:`subset_dataset` is the view of a dataset that training and scoring read for such a split.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from tipseg.data.format import Dataset, Procedure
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


def time_order(dataset: Dataset, procedure: str) -> list[int]:
    """The frame indices of ``procedure`` in time order (by timestamp, then by frames.csv row)."""
    frames = dataset.procedures[procedure].frames
    return sorted(range(len(frames)), key=lambda i: (frames[i].timestamp_s, i))


def evenly_spaced(indices, k: int) -> tuple[int, ...]:
    """``k`` of ``indices`` (a time-ordered list), spread evenly from the first to the last."""
    indices = list(indices)
    if not 1 <= k <= len(indices):
        raise ValueError(f"cannot pick {k} of {len(indices)} frames")
    if k == 1:
        return (indices[0],)
    return tuple(indices[round(j * (len(indices) - 1) / (k - 1))] for j in range(k))


class DomainGapSplit(NamedTuple):
    """The frames of one unit of ``tipseg bench domain-gap`` (see :func:`domain_gap_split`); frame
    indices into each procedure's frames.csv, per procedure in dataset.yaml order."""

    procedure: str  #: P, whose test frames both arms are scored on
    test: tuple[int, ...]  #: P's test frames: the last stretch of its video
    gap: tuple[int, ...]  #: P's frames between its training stretch and its test frames, used by neither arm
    stretch: tuple[int, ...]  #: P's early stretch, the only frames of P the in-distribution arm may train on
    lopo: dict[str, tuple[int, ...]]  #: the LOPO arm's training frames (the other procedures only)
    in_distribution: dict[str, tuple[int, ...]]  #: the in-distribution arm's (every procedure, P from ``stretch``)

    @property
    def train_frames(self) -> int:
        """Training frames of each arm (the two arms have the same number)."""
        return sum(map(len, self.lopo.values()))


def domain_gap_split(dataset: Dataset, procedure: str, test_fraction: float = 0.3,
                     gap_fraction: float = 0.2) -> DomainGapSplit:
    """LOPO and in-distribution training frames of the same size for held-out ``procedure`` P.

    P's ``n`` frames in time order are cut into three stretches: its **test frames**, the last
    ``ceil(test_fraction * n)``; before them a **gap** of ``ceil(gap_fraction * n)`` frames that neither arm
    trains on; and the **early stretch**, the rest from the start of the video. "Well apart" thus means that
    at least ``gap_fraction`` of P's video (in frames; ``tipseg bench domain-gap`` reports it in seconds too)
    lies between any frame the in-distribution arm trains on and any test frame; frames next to each other
    in time share pose, light and view, and would make the in-distribution score a memory test.

    With ``K`` procedures, the in-distribution arm trains on ``m`` frames of every procedure, ``N = K m`` in
    all: P's evenly spaced over its early stretch, each other procedure's evenly spaced over its whole video.
    The LOPO arm trains on the same ``N`` frames' worth from the ``K - 1`` other procedures (``N // (K - 1)``
    each, evenly spaced over the whole video; the remainder one more frame each for the first procedures).
    ``m`` is the largest share both arms can draw: ``min(len(early stretch), floor(n_min (K - 1) / K))``,
    ``n_min`` the fewest frames of another procedure.
    """
    names = list(dataset.procedures)
    check_procedures(dataset, [procedure])
    if len(names) < 2:
        raise TipsegError(f"the domain gap needs at least 2 procedures; the dataset has {len(names)}",
                          f"{dataset.root}/dataset.yaml")
    if not (0 < test_fraction < 1 and 0 < gap_fraction < 1 and test_fraction + gap_fraction < 1):
        raise TipsegError(f"test_fraction {test_fraction} and gap_fraction {gap_fraction} must be in (0, 1) "
                          "with a sum below 1")
    order = time_order(dataset, procedure)
    n = len(order)
    n_test, n_gap = math.ceil(test_fraction * n), math.ceil(gap_fraction * n)
    if n - n_test - n_gap < 1:
        raise TipsegError(f"procedure {procedure} has {n} frames; the domain-gap split needs at least 3 (test "
                          f"frames, a gap, an early stretch to train on)", dataset.procedures[procedure].folder / "frames.csv")
    stretch, gap, test = order[:n - n_test - n_gap], order[n - n_test - n_gap:n - n_test], order[n - n_test:]
    others = [q for q in names if q != procedure]
    k = len(names)
    m = min(len(stretch), min(len(dataset.procedures[q].frames) for q in others) * (k - 1) // k)
    if m < 1:
        raise TipsegError(f"too few frames for the domain-gap split of {procedure} (another procedure has "
                          f"{min(len(dataset.procedures[q].frames) for q in others)})", f"{dataset.root}/dataset.yaml")
    in_dist = {q: evenly_spaced(stretch if q == procedure else time_order(dataset, q), m) for q in names}
    each, extra = divmod(k * m, k - 1)
    lopo = {q: evenly_spaced(time_order(dataset, q), each + (j < extra)) for j, q in enumerate(others)}
    return DomainGapSplit(procedure, tuple(test), tuple(gap), tuple(stretch), lopo, in_dist)


def subset_dataset(dataset: Dataset, frames: dict[str, tuple[int, ...] | list[int]]) -> Dataset:
    """A view of ``dataset`` holding only ``frames`` (``{procedure: frame indices}``, in that order): what
    training and scoring read, so that :func:`tipseg.engine.train.train` and
    :func:`tipseg.engine.evaluate.evaluate_network`, which take whole procedures, see a split's frames."""
    procs = {}
    for name, idx in frames.items():
        p = dataset.procedures[name]
        procs[name] = Procedure(p.name, p.folder, p.dataset_root, p.camera_left, p.camera_right, p.T_left_right,
                                [p.frames[i] for i in idx], p.instrument_types, p.static_camera)
    return Dataset(dataset.name, dataset.root, dataset.instruments, procs, dataset.parts, dataset.meta)
