"""Interrupted training: a run killed with -9 mid-epoch and resumed ends with the weights of an
uninterrupted run; last.ckpt always holds the latest epoch; a finished run is not trained again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from tipseg.config import train_config
from tipseg.engine.run_checkpoints import saved_epoch
from tipseg.engine.train import train

PROCS = ["porcine_distal_gastrectomy", "cadaver_tme"]


def _cfg(epochs=4, val_fraction=0.0, method="unet", dropout=0.0):
    cfg = train_config("tiny", method=method, epochs=epochs, seed=3, val_fraction=val_fraction)
    return cfg.model_copy(update={"model": cfg.model.model_copy(update={"dropout": dropout})})


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _assert_same_weights(a, b):
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    differ = [k for k in wa if not torch.equal(wa[k], wb[k])]
    assert not differ, f"{len(differ)} of {len(wa)} tensors differ after resume, e.g. {differ[:3]}"


KILLER = textwrap.dedent("""
    import os, signal, sys
    from tipseg.engine import module
    from tipseg.engine.train import train

    step = module.SegmentationModule.training_step
    def killing_step(self, batch, batch_idx):
        if self.current_epoch == 2 and batch_idx == 1:
            os.kill(os.getpid(), signal.SIGKILL)   # mid-epoch, after epoch 1's checkpoints
        return step(self, batch, batch_idx)
    module.SegmentationModule.training_step = killing_step
    sys.path.insert(0, sys.argv[5])
    from test_resume import _cfg
    cfg = _cfg(method=sys.argv[3], dropout=float(sys.argv[4]))
    train(sys.argv[1], ["porcine_distal_gastrectomy", "cadaver_tme"], sys.argv[2], cfg, "tiny", progress=False)
""")


@pytest.mark.parametrize("method, dropout", [("unet", 0.0), ("vkgl", 0.2)])  # dropout: the step's own draws
def test_kill_9_mid_epoch_then_resume_equals_uninterrupted(tiny_dataset, tmp_path, method, dropout):
    whole = train(tiny_dataset, PROCS, tmp_path / "whole", _cfg(method=method, dropout=dropout), "tiny",
                  progress=False)
    cut = tmp_path / "cut"
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    here = os.path.dirname(__file__)
    proc = subprocess.run([sys.executable, "-c", KILLER, str(tiny_dataset), str(cut), method, str(dropout), here],
                          check=False, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert saved_epoch(cut / "checkpoints" / "last.ckpt") == 1  # the last whole epoch before the kill
    resumed = train(tiny_dataset, PROCS, cut, _cfg(method=method, dropout=dropout), "tiny", resume=True,
                    progress=False)
    assert resumed.last_epoch == whole.last_epoch == 3
    _assert_same_weights(whole.last, resumed.last)
    curves = (cut / "curves.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in curves[1:]] == ["0", "1", "2", "3"]
    assert curves[1:] == (tmp_path / "whole" / "curves.csv").read_text().splitlines()[1:]


def test_last_ckpt_holds_the_last_epoch_when_validation_stays_flat(tiny_dataset, tmp_path, monkeypatch):
    from tipseg.engine import module

    def flat_validation(self, batch, batch_idx):  # a score that never improves after epoch 0
        self.log("val/tip_dice", 0.5, on_epoch=True, batch_size=1)

    monkeypatch.setattr(module.SegmentationModule, "validation_step", flat_validation)
    res = train(tiny_dataset, PROCS, tmp_path / "run", _cfg(epochs=3, val_fraction=0.34), "tiny", progress=False)
    assert saved_epoch(res.last) == 2
    assert saved_epoch(res.best) == 0 == res.best_epoch
    assert res.last_epoch == 2
    assert "best.ckpt holds epoch 1" in res.checkpoint_line() and "last.ckpt holds epoch 3 of 3" in res.checkpoint_line()


def test_resume_of_a_finished_run_trains_nothing(tiny_dataset, tmp_path, tipseg_main):
    out = tmp_path / "run"
    args = ["train", tiny_dataset, "-p", PROCS[0], "-p", PROCS[1], "--out", out, "--method", "unet",
            "--preset", "tiny", "--epochs", "2", "--seed", "3"]
    code, stdout, err = tipseg_main(*args)
    assert code == 0, err
    assert "last.ckpt holds epoch 2 of 2" in stdout
    last = out / "checkpoints" / "last.ckpt"
    before = (last.read_bytes(), (out / "curves.csv").read_text(), (out / "train.json").read_text())
    code, stdout, err = tipseg_main(*args, "--resume")
    assert code == 0, err
    assert "already finished" in stdout and "nothing trained" in stdout
    assert before == (last.read_bytes(), (out / "curves.csv").read_text(), (out / "train.json").read_text())


def test_a_truncated_last_checkpoint_is_refused_on_resume(tiny_dataset, tmp_path, tipseg_main):
    out = tmp_path / "run"
    args = ["train", tiny_dataset, "-p", PROCS[0], "--out", out, "--method", "unet", "--preset", "tiny",
            "--epochs", "2"]
    assert tipseg_main(*args)[0] == 0
    last = out / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    code, _, err = tipseg_main(*args, "--resume")
    assert code == 2
    assert "last.ckpt" in err and "not a readable tipseg checkpoint" in err
    assert len(err.strip().splitlines()) == 1, err
