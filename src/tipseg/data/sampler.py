"""A shuffling sampler whose every draw is a function of (seed, epoch): training resumes exactly.

``torch.utils.data.RandomSampler`` draws its order from the global RNG when its iterator is made, and
Lightning makes the first iterator of a run (or of a resumed run) before any epoch hook runs, so a run
resumed at epoch ``k`` would see another order, and other augmentations, than the uninterrupted run.
Here the order of epoch ``e`` is ``randperm(n)`` seeded by ``(seed, e)``, and each item comes with its own
augmentation seed ``(seed, e, position)`` (:class:`tipseg.data.torch_dataset.FrameSet` draws the item's
random transforms from it), so epoch ``e`` is the same whether it follows epoch ``e - 1`` in one process
or starts a resumed one, and whatever the number of DataLoader workers.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


def mix_seed(*words: int) -> int:
    """A 63-bit seed from integers (numpy's SeedSequence: well mixed, stable across versions)."""
    return int(np.random.SeedSequence([int(w) & 0xFFFFFFFF for w in words]).generate_state(2, np.uint64)[0] >> 1)


class EpochSampler(Sampler):
    """Yields ``(index, item_seed)`` pairs in a per-epoch order; Lightning calls :meth:`set_epoch`."""

    def __init__(self, n: int, seed: int, epoch: int = 0):
        self.n, self.seed, self.epoch = int(n), int(seed), int(epoch)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        g = torch.Generator().manual_seed(mix_seed(self.seed, self.epoch))
        order = torch.randperm(self.n, generator=g).tolist()
        return iter([(i, mix_seed(self.seed, self.epoch, pos)) for pos, i in enumerate(order)])
