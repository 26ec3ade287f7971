"""Training, evaluation and cross-validation through the entry point: a one-epoch `tiny` cv run of every
method and ablation, skip of finished folds, resume after an interruption, determinism, and DDP on gloo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

FAST = ("--preset", "tiny", "--epochs", "1", "--max-batches", "1")
ALL = ("vkgl", "unet", "deeplabv3", "swin", "colleoni")
VARIANTS = ("vis", "vis+gcn", "vis+kin", "vis+kin+gcn")


@pytest.fixture(autouse=True)
def _dirty_tree_allowed(monkeypatch):
    """`tipseg cv` refuses a dirty git tree unless told; these tests run on developers' dirty trees too."""
    monkeypatch.setenv("TIPSEG_ALLOW_DIRTY", "1")


def _procs(root: Path) -> list[str]:
    import yaml

    return yaml.safe_load((root / "dataset.yaml").read_text())["procedures"]


def test_cv_trains_every_method_and_ablation_and_writes_the_tables(tiny_dataset, tmp_path, tipseg_main):
    out = tmp_path / "cv"
    test_fold = _procs(tiny_dataset)[0]
    args = ["cv", tiny_dataset, "--out", out, "--fold", test_fold, *FAST]
    for m in ALL:
        args += ["--methods", m]
    for v in VARIANTS:
        args += ["--variants", v]
    code, stdout, err = tipseg_main(*args)
    assert code == 0, err
    assert "9 fold(s) trained" in stdout
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert len(runs) == 9 and any(r.startswith("vkgl-vis_gcn-seed0-") for r in runs)
    for name in ("table1", "table2", "table3", "statistics"):
        for ext in ("md", "csv", "json"):
            assert (out / f"{name}.{ext}").is_file(), f"{name}.{ext}"
    t1 = json.loads((out / "table1.json").read_text())
    assert {r["label"] for r in t1["rows"]} >= set(ALL)
    assert "made by: tipseg cv" in (out / "table1.md").read_text().splitlines()[0]
    t3 = (out / "table3.md").read_text()
    assert "vis+kin+gcn" in t3
    assert (out / "boxplot_tip_dice.png").stat().st_size > 5000 and (out / "qualitative.png").is_file()
    metrics = json.loads(next((out / "runs").glob("vkgl-seed0-*/*/metrics.json")).read_text())
    assert set(metrics["modes"]) == {"bn", "none"} and metrics["params_m"] > 0 and metrics["fps"] > 0
    assert metrics["provenance"]["seed"] == 0 and metrics["provenance"]["config"]["method"] == "vkgl"
    assert "node_cosine_between_images" in metrics["modes"]["bn"]

    # finished folds are never rerun: the small files are enough
    code, stdout, _ = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", test_fold, "--methods", "unet", *FAST)
    assert code == 0 and "0 fold(s) trained, 1 already done" in stdout
    code, stdout, _ = tipseg_main("cv", tiny_dataset, "--out", out, "--methods", "unet", "--report-only", *FAST)
    assert code == 0 and "0 fold(s) trained, 1 already done, 1 not run yet" in stdout  # the other fold: not trained

    # evaluate a fold checkpoint on the procedure it never saw, with and without test-time BN
    ckpt = next((out / "runs").glob("colleoni-seed0-*/*/checkpoints/best.ckpt"))
    code, stdout, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", test_fold, "--json")
    assert code == 0, err
    res = json.loads(stdout)
    assert set(res["modes"]) == {"bn", "none"} and res["modes"]["bn"]["images"] == 3
    assert res["modes"]["bn"]["test_time"] == {"mode": "bn", "batches": 1}  # 3 frames: [2, 1], the 1 left out

    # a checkpoint of another method or preset is refused
    code, _, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", test_fold, "--method", "vkgl")
    assert code == 2 and "of method 'colleoni', not 'vkgl'" in err
    code, _, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", test_fold, "--preset", "cpu")
    assert code == 2 and "of preset 'tiny', not 'cpu'" in err


def test_an_interrupted_fold_resumes_from_its_last_checkpoint(tiny_dataset, tmp_path, monkeypatch):
    from tipseg.config import train_config
    from tipseg.engine import cross_validation as cv
    from tipseg.engine.module import SegmentationModule

    base = train_config("tiny", epochs=2)
    fold = _procs(tiny_dataset)[1]

    def crash_in_second_epoch(self):
        if self.current_epoch == 1:
            raise KeyboardInterrupt
    monkeypatch.setattr(SegmentationModule, "on_train_epoch_start", crash_in_second_epoch, raising=False)
    with pytest.raises((KeyboardInterrupt, SystemExit)):
        cv.cross_validate(tiny_dataset, ["vkgl"], tmp_path / "cv", base, "tiny", folds=[fold], log=lambda m: None)
    fdir = next((tmp_path / "cv" / "runs").glob("vkgl-*")) / fold
    assert (fdir / "checkpoints" / "last.ckpt").is_file() and not (fdir / "metrics.json").exists()

    monkeypatch.undo()
    res = cv.cross_validate(tiny_dataset, ["vkgl"], tmp_path / "cv", base, "tiny", folds=[fold], log=lambda m: None)
    assert res["folds_run"] == 1
    metrics = json.loads((fdir / "metrics.json").read_text())
    assert metrics["epochs"] == 2
    curves = (fdir / "curves.csv").read_text().splitlines()
    assert [c.split(",")[0] for c in curves[1:]] == ["0", "1"]  # both parts of the learning curve kept
    assert not (fdir / "checkpoints" / "last.ckpt").exists() and (fdir / "checkpoints" / "best.ckpt").is_file()


def test_training_is_seeded_and_deterministic_on_cpu(tiny_dataset, tmp_path):
    from tipseg.config import train_config
    from tipseg.engine.checkpoint import load_checkpoint
    from tipseg.engine.train import train

    procs = _procs(tiny_dataset)
    states = []
    for k in range(2):
        r = train(tiny_dataset, procs[:1], tmp_path / f"r{k}", train_config("tiny", epochs=1), "tiny",
                  progress=False, limit_train_batches=2)
        states.append(load_checkpoint(r.last).state_dict)
    assert states[0].keys() == states[1].keys()
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    other = train(tiny_dataset, procs[:1], tmp_path / "r2", train_config("tiny", epochs=1, seed=1), "tiny",
                  progress=False, limit_train_batches=2)
    s2 = load_checkpoint(other.last).state_dict
    assert not all(torch.equal(states[0][k], s2[k]) for k in s2)


def test_ddp_on_two_cpu_processes_with_gloo(tiny_dataset, tmp_path):
    tipseg = Path(sys.executable).with_name("tipseg")
    out = tmp_path / "ddp"
    env = os.environ | {"OMP_NUM_THREADS": "1", "MASTER_PORT": "29517"}
    done = subprocess.run(
        [str(tipseg), "train", str(tiny_dataset), "-p", _procs(tiny_dataset)[0], "--out", str(out), "--preset", "tiny",
         "--epochs", "1", "--max-batches", "2", "--devices", "2", "--accelerator", "cpu", "--strategy", "ddp"],
        check=False, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads((out / "train.json").read_text())
    assert record["devices"] == 2
    assert (out / "checkpoints" / "last.ckpt").is_file()


def test_robustness_sweep_scores_the_fold_models_on_scaled_kinematics_errors(tiny_dataset, tmp_path, tipseg_main):
    from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
    from tipseg.synth.generator import generate

    d = SYNTH_PRESETS["tiny"].model_dump()
    exact = tmp_path / "dev0"
    generate(exact, load_config(SynthConfig, d | {"workers": 1, "deviation": d["deviation"] | {"scale": 0.0}}),
             progress=False)
    out = tmp_path / "cv"
    fold = _procs(tiny_dataset)[0]
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", "colleoni",
                                    "--methods", "unet", *FAST, "--robustness", f"0={exact}",
                                    "--robustness", f"1={tiny_dataset}")
    assert code == 0, err
    points = json.loads((out / "robustness.json").read_text())["points"]
    by = {(p["label"], p["scale"]): p["tip_dice"] for p in points}
    assert set(by) == {("colleoni", 0.0), ("colleoni", 1.0), ("unet", 0.0), ("unet", 1.0)}
    assert by[("unet", 0.0)] == by[("unet", 1.0)]  # image-only: a flat reference
    # at scale 1 the sweep re-scores the very data the fold was tested on: the same number as the cv run
    t2 = {r["label"]: r for r in json.loads((out / "table1.json").read_text())["rows"]}
    assert by[("colleoni", 1.0)] * 100 == pytest.approx(t2["colleoni"]["tip_dice"], abs=1e-2)
    assert (out / "robustness.png").stat().st_size > 5000 and "image only" in (out / "robustness.md").read_text()
    assert next(out.glob("runs/colleoni-*/*/robustness/scale-0.csv")).is_file()
    # each kinematics row against the best image-only method over procedures (one fold here: no interval)
    versus = {v["scale"]: v for v in json.loads((out / "robustness.json").read_text())["versus_image_only"]}
    assert set(versus) == {0.0, 1.0} and versus[1.0]["versus"] == "unet" and versus[1.0]["folds"] == 1
    assert versus[1.0]["mean_diff"] == pytest.approx(by[("colleoni", 1.0)] - by[("unet", 1.0)], abs=1e-9)
    assert "Against the best image-only method (unet)" in (out / "robustness.md").read_text()
    # with --correct-kinematics the kinematics method gets a closed-loop row at every scale (unet does not)
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", "colleoni",
                               "--methods", "unet", *FAST, "--robustness", f"0={exact}", "--robustness",
                               f"1={tiny_dataset}", "--correct-kinematics")
    assert code == 0, err
    closed = {(p["label"], p["scale"]): p["tip_dice"] for p in json.loads((out / "robustness.json").read_text())["points"]}
    assert set(closed) == set(by) | {("colleoni + closed loop", 0.0), ("colleoni + closed loop", 1.0)}
    assert {k: v for k, v in closed.items() if "closed" not in k[0]} == by  # the open-loop rows were reused
    assert len(list(out.glob("runs/colleoni-*/*/robustness/scale-*-closed-loop-*.csv"))) == 2
    # at scale 1 the closed-loop row is cv's own closed loop on the same data (closed_loop.json)
    cl = json.loads((out / "closed_loop.json").read_text())["folds"][0]
    assert closed[("colleoni + closed loop", 1.0)] == pytest.approx(cl["closed"], abs=1e-6)
    assert "colleoni + closed loop" in (out / "robustness.md").read_text()
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--methods", "unet", *FAST, "--robustness", "two=x")
    assert code == 2 and "SCALE=DATASET" in err
    # a draw with other images (here another seed; a subset of the procedures does the same) is refused up front
    other = tmp_path / "seed1"
    generate(other, load_config(SynthConfig, d | {"workers": 1, "seed": 1}), progress=False)
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", tmp_path / "cv2", "--fold", fold, "--methods", "colleoni",
                               *FAST, "--robustness", f"1={other}")
    assert code == 2 and "differ from the cross-validation dataset's" in err, err
    assert not (tmp_path / "cv2" / "runs").exists()  # nothing trained


def test_cv_closes_the_loop_for_kinematics_methods_and_pairs_each_image(tiny_dataset, tmp_path, tipseg_main):
    """--correct-kinematics (issue 10): the kinematics method's fold model is scored again with the loop
    closed, paired per image with its open-loop score; image-only methods are left out; a rerun reuses the
    committed rows."""
    out = tmp_path / "cv"
    fold = _procs(tiny_dataset)[0]
    args = ("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", "vkgl", "--methods", "unet", *FAST,
            "--correct-kinematics")
    code, _, err = tipseg_main(*args)
    assert code == 0, err
    res = json.loads((out / "closed_loop.json").read_text())
    assert [t["label"] for t in res["folds"]] == ["vkgl"] and set(res["pooled"]) == {"vkgl"}
    t = res["folds"][0]
    assert t["images"] > 0 and 0 <= t["closed"] <= 1 and t["diff"]["mean_diff"] == pytest.approx(t["closed"] - t["open"])
    assert "**pooled**" in (out / "closed_loop.md").read_text()
    rows = next(out.glob("runs/vkgl-*/*/closed-loop-*/per_image_tt-bn.csv"))
    before = rows.stat().st_mtime_ns
    code, _, err = tipseg_main(*args)
    assert code == 0, err
    assert rows.stat().st_mtime_ns == before  # not recomputed


# ---------------------------------------------------------------------------------------------------
# issue 17: fold locks, interrupted folds, dirty trees
# ---------------------------------------------------------------------------------------------------
def _quiet(_msg):
    pass


def test_cv_respects_a_fold_held_on_another_host_and_exits_2_naming_it(tiny_dataset, tmp_path, tipseg_main):
    from tipseg.lockfile import this_process

    out = tmp_path / "cv"
    a, b = _procs(tiny_dataset)
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--fold", a, "--methods", "unet", *FAST)
    assert code == 0, err
    run = next((out / "runs").glob("unet-*"))
    (run / b).mkdir()
    (run / b / ".lock").write_text(json.dumps(this_process() | {"hostname": "node17.cluster.example", "pid": 4242}))
    code, _, err = tipseg_main("cv", tiny_dataset, "--out", out, "--methods", "unet", *FAST)
    assert code == 2 and "Traceback" not in err
    assert "1 fold(s) held by a process of another host are not finished" in err and f"{run.name}/{b}" in err
    assert "node17.cluster.example" in err and (out / "table1.md").is_file()  # tables of the finished folds
    assert not (run / b / "metrics.json").exists() and (run / b / ".lock").is_file()  # never taken over


def test_cv_waits_for_a_live_holder_on_this_host_and_takes_the_fold_over_when_it_dies(tiny_dataset, tmp_path,
                                                                                       monkeypatch):
    from tipseg.config import train_config
    from tipseg.engine import cross_validation as cv
    from tipseg.lockfile import process_start_time, this_process

    base = train_config("tiny", epochs=1)
    fold = _procs(tiny_dataset)[1]
    # the run id: from a report-only call, which trains nothing
    cv.cross_validate(tiny_dataset, ["unet"], tmp_path / "cv", base, "tiny", folds=[fold], report_only=True,
                      log=_quiet)
    fdir = next((tmp_path / "cv" / "runs").glob("unet-*")) / fold
    holder = subprocess.Popen(["sleep", "2"])
    start, source = process_start_time(holder.pid)
    fdir.mkdir(parents=True)
    (fdir / ".lock").write_text(json.dumps(this_process() | {"pid": holder.pid, "start_time": start,
                                                              "start_time_source": source}))
    monkeypatch.setattr(cv, "WAIT_POLL_S", 0.2)
    said: list[str] = []
    try:
        res = cv.cross_validate(tiny_dataset, ["unet"], tmp_path / "cv", base, "tiny", folds=[fold],
                                log=said.append, limit_train_batches=1)
    finally:
        holder.kill()
        holder.wait()
    assert any("waiting for pid" in m for m in said) and any("taking over a stale lock" in m for m in said)
    assert res["folds_run"] == 1 and (fdir / "metrics.json").is_file() and not (fdir / ".lock").exists()


def test_a_fold_killed_before_its_marker_is_redone_and_a_finished_one_is_not(tiny_dataset, tmp_path, monkeypatch):
    """metrics.json is written last and whole: a fold killed after its per-image CSVs (or leaving a torn
    temporary metrics file and the lock of its dead process) is redone; a finished fold never is."""
    from tipseg.config import train_config
    from tipseg.engine import cross_validation as cv
    from tipseg.engine import evaluate

    base = train_config("tiny", epochs=1)
    a, b = _procs(tiny_dataset)
    out = tmp_path / "cv"
    cv.cross_validate(tiny_dataset, ["unet"], out, base, "tiny", folds=[a], log=_quiet, limit_train_batches=1)
    done = next((out / "runs").glob("unet-*")) / a
    finished = (done / "metrics.json").read_bytes()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(evaluate, "measure_fps", killed)
    with pytest.raises(KeyboardInterrupt):
        cv.cross_validate(tiny_dataset, ["unet"], out, base, "tiny", log=_quiet, limit_train_batches=1)
    fdir = done.parent / b
    assert (fdir / "per_image_tt-bn.csv").is_file() and not (fdir / "metrics.json").exists()
    assert not (fdir / ".lock").exists()  # released on the way out
    (fdir / ".metrics.json.tmp-1-deadbeef").write_text('{"label": "un')  # what a SIGKILL mid-write leaves
    dead = subprocess.Popen(["true"])
    dead.wait()
    (fdir / ".lock").write_text(json.dumps({"pid": dead.pid, "hostname": __import__("socket").gethostname()}))
    monkeypatch.undo()
    monkeypatch.setenv("TIPSEG_ALLOW_DIRTY", "1")
    said: list[str] = []
    res = cv.cross_validate(tiny_dataset, ["unet"], out, base, "tiny", log=said.append, limit_train_batches=1)
    assert res["folds_run"] == 1 and res["folds_skipped"] == 1
    assert (done / "metrics.json").read_bytes() == finished and (fdir / "metrics.json").is_file()
    assert any("taking over a stale lock" in m and "is gone" in m for m in said)


def test_cv_refuses_a_dirty_tree_unless_allowed_and_records_the_diff(tiny_dataset, tmp_path, tipseg_main,
                                                                   monkeypatch):
    import tipseg.provenance as prov

    diff = b"diff --git a/src/x.py b/src/x.py\n+changed\n"
    monkeypatch.setattr(prov, "_git_state_cached", lambda path: ("a" * 40, ("M\tsrc/x.py",), (), diff))
    monkeypatch.delenv("TIPSEG_ALLOW_DIRTY")
    out = tmp_path / "cv"
    fold = _procs(tiny_dataset)[0]
    args = ("cv", tiny_dataset, "--out", out, "--fold", fold, "--methods", "unet", *FAST)
    code, _, err = tipseg_main(*args)
    assert code == 2 and "error: tipseg cv: the git work tree has uncommitted changes (src/x.py)" in err
    assert "--allow-dirty" in err and not list(out.glob("runs/*/*/checkpoints"))
    assert not list(out.glob("runs/*/*/.lock"))  # the refused call leaves no lock behind
    code, _, err = tipseg_main(*args, "--allow-dirty")
    assert code == 0, err
    mj = next(out.glob("runs/unet-*/*/metrics.json"))
    git = json.loads(mj.read_text())["provenance"]["git"]
    assert git["dirty"] and git["changed"] == ["M\tsrc/x.py"] and git["diff_bytes"] == len(diff)
    assert (mj.parent / git["diff_file"]).read_bytes() == diff
