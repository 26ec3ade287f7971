"""`tipseg bench model --json`: one JSON object with params, latency and the fold arithmetic."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from tipseg.bench.model import FOLD_TRAIN_FRAMES, _simulated_fold, bench_model
from tipseg.cli import app
from tipseg.config import MODEL_PRESETS


def test_bench_model_reports_both_networks_and_the_fold_estimate():
    result = bench_model(("tiny",), train_steps=1)
    tiny = result["presets"]["tiny"]
    assert tiny["input_size"] == 64 and tiny["runs"] >= 3
    assert tiny["vkgl"]["params_m"] > 0 and tiny["unet_resnet34"]["params_m"] > 20  # smp resnet34 U-Net ~24 M
    assert tiny["vkgl"]["latency_ms"] > 0 and tiny["unet_resnet34"]["latency_ms"] > 0
    train = tiny["train"]
    cfg = MODEL_PRESETS["tiny"]
    assert train["steps_per_epoch"] == math.ceil(FOLD_TRAIN_FRAMES / cfg.batch_size)
    assert math.isclose(train["fold_train_s_estimate"], cfg.epochs * train["steps_per_epoch"] * train["step_s"],
                        abs_tol=0.1 + 0.01 * train["fold_train_s_estimate"])
    prov = result["provenance"]
    assert prov["seed"] == 0 and prov["config"]["tiny"]["embed_dim"] == cfg.embed_dim and prov["cpu_count"] >= 1


def test_bench_model_cli_prints_one_json_object_and_rejects_unknown_presets(tmp_path):
    runner = CliRunner()
    out = tmp_path / "bench.json"
    res = runner.invoke(app, ["bench", "model", "--json", "--preset", "tiny", "--out", str(out)])
    assert res.exit_code == 0, res.output
    printed = json.loads(res.stdout)
    assert printed["benchmark"] == "model" and json.loads(out.read_text())["presets"].keys() == {"tiny"}
    res = runner.invoke(app, ["bench", "model", "--preset", "huge"])
    assert res.exit_code != 0 and "unknown model preset 'huge'" in str(res.exception)


def _count_frames(monkeypatch) -> tuple[list[int], list[int]]:
    """Wrap bench/model.py's _trainer: the batch sizes its train steps and its predictions see."""
    import tipseg.bench.model as bench_model_module

    trained, predicted = [], []
    real_trainer = bench_model_module._trainer

    def counting_trainer(cfg, seed, memory_format):
        train_step, predict = real_trainer(cfg, seed, memory_format)

        def counted_train_step(image, render, target):
            trained.append(len(image))
            return train_step(image, render, target)

        def counted_predict(image, render):
            predicted.append(len(image))
            return predict(image, render)

        return counted_train_step, counted_predict

    monkeypatch.setattr(bench_model_module, "_trainer", counting_trainer)
    return trained, predicted


def test_simulated_fold_runs_every_epoch_and_the_test_frames(monkeypatch):
    """The fold trains on every frame of every epoch and predicts the test frames: counted at the trainer."""
    trained, predicted = _count_frames(monkeypatch)
    cfg = MODEL_PRESETS["tiny"].model_copy(update={"epochs": 2, "batch_size": 40})
    fold = _simulated_fold(cfg, seed=0, test_frames=80)
    assert sum(trained) == 2 * FOLD_TRAIN_FRAMES and len(trained) == 2 * math.ceil(FOLD_TRAIN_FRAMES / 40)
    assert predicted == [40, 40]
    assert fold["epochs"] == 2 and len(fold["elapsed_s_after_epoch"]) == 2
    assert fold["elapsed_s_after_epoch"][0] <= fold["elapsed_s_after_epoch"][1] <= fold["train_s"] + 0.1
    assert fold["test_frames"] == 80 and fold["test_s"] >= 0


@pytest.mark.parametrize(("test_frames", "batches"), [(8, [8]), (100, [40, 40, 20]), (0, [])])
def test_simulated_fold_predicts_exactly_the_test_frames(monkeypatch, test_frames, batches):
    """A last batch smaller than the batch size is cut at ``test_frames`` (8 frames at batch 40: 8, not 40)."""
    trained, predicted = _count_frames(monkeypatch)
    cfg = MODEL_PRESETS["tiny"].model_copy(update={"epochs": 0, "batch_size": 40})  # prediction only
    fold = _simulated_fold(cfg, seed=0, test_frames=test_frames)
    assert trained == [] and predicted == batches and fold["test_frames"] == test_frames


def test_simulated_fold_refuses_more_test_frames_than_it_simulates():
    with pytest.raises(ValueError, match=f"test_frames must be 0..{FOLD_TRAIN_FRAMES}"):
        _simulated_fold(MODEL_PRESETS["tiny"], seed=0, test_frames=FOLD_TRAIN_FRAMES + 1)
