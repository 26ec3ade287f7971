"""Checkpoint writes are whole or not at all: a save that dies half-way leaves the previous file loadable."""

from __future__ import annotations

import pytest
import torch

from tipseg.engine.run_checkpoints import RunCheckpoints


class DyingTrainer:
    """Writes half a checkpoint to the path it is given, then dies (a kill or a full disk mid-write)."""

    is_global_zero = True

    def save_checkpoint(self, path):
        with open(path, "wb") as f:
            f.write(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")


def test_a_save_that_dies_mid_write_leaves_the_old_checkpoint_whole(tmp_path):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    old = {"epoch": 4, "state_dict": {"net.w": torch.arange(3.0)}}
    torch.save(old, folder / "last.ckpt")
    ckpts = RunCheckpoints(folder)
    with pytest.raises(OSError):
        ckpts._save(DyingTrainer(), ckpts.last)
    back = torch.load(folder / "last.ckpt", weights_only=True)
    assert back["epoch"] == 4 and torch.equal(back["state_dict"]["net.w"], torch.arange(3.0))
    assert sorted(p.name for p in folder.iterdir()) == ["last.ckpt"]  # no temporary file left
