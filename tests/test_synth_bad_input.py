"""Bad input to `tipseg synth`: a bad profile, an existing dataset, an interrupted run."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import group_alive

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data import validate_dataset
from tipseg.errors import TipsegError
from tipseg.synth import frame as frame_module
from tipseg.synth.generator import generate
from tipseg.synth.profiles import load_profile

TIPSEG = [str(Path(sys.executable).with_name("tipseg"))]


def _one(**kw) -> SynthConfig:
    d = SYNTH_PRESETS["tiny"].model_dump() | {"procedures": ["cadaver_tme"], "frames_per_procedure": 1,
                                              "workers": 1} | kw
    return load_config(SynthConfig, d)


def _run(*args, **kw):
    return subprocess.run([*TIPSEG, *args], capture_output=True, text=True, timeout=300, check=False, **kw)


def test_bad_profile_field_via_cli_is_one_line_exit_2(tmp_path):
    d = load_profile("cadaver_tme").model_dump(mode="json")
    d["name"] = "my_procedure"
    d["lighting"]["vignetting"] = 1.5
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    res = _run("synth", str(tmp_path / "out"), "--preset", "tiny", "--profile", str(bad))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "lighting.vignetting" in lines[0] and "bad.yaml" in lines[0]
    assert not (tmp_path / "out").exists()


def test_user_profile_adds_a_sixth_procedure_without_code(tmp_path):
    d = load_profile("cadaver_tme").model_dump(mode="json")
    d["name"] = "my_procedure"
    d["tissue"]["base_rgb"] = [0.5, 0.5, 0.8]
    mine = tmp_path / "mine.yaml"
    mine.write_text(yaml.safe_dump(d))
    out = tmp_path / "out"
    res = _run("synth", str(out), "--preset", "tiny", "--frames", "1", "--procedure", "cadaver_tme",
               "--profile", str(mine), "--workers", "1")
    assert res.returncode == 0, res.stderr
    report = validate_dataset(out)
    assert report.ok and sorted(report.dataset.procedures) == ["cadaver_tme", "my_procedure"]


def test_existing_dataset_is_not_overwritten_without_flag(tmp_path):
    out = tmp_path / "ds"
    generate(out, _one(), progress=False)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(TipsegError, match="already exists"):
        generate(out, _one(seed=5), progress=False)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    res = _run("synth", str(out), "--preset", "tiny", "--frames", "1", "--procedure", "cadaver_tme")
    assert res.returncode == 2 and "--overwrite" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    generate(out, _one(seed=5), overwrite=True, progress=False)
    assert validate_dataset(out).ok
    # a non-empty folder that is not a dataset is never replaced, even with overwrite
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "keep.txt").write_text("mine")
    with pytest.raises(TipsegError):
        generate(junk, _one(), overwrite=True, progress=False)
    assert (junk / "keep.txt").read_text() == "mine"


def _leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = frame_module.FrameRenderer.render

    def render_then_interrupt(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 1:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(frame_module.FrameRenderer, "render", render_then_interrupt)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        generate(out, _one(frames_per_procedure=3), progress=False)
    assert calls["n"] == 2 and not out.exists() and not _leftovers(tmp_path)
    assert not validate_dataset(out).ok


def test_sigterm_during_cli_run_leaves_nothing_validate_accepts(tmp_path):
    out = tmp_path / "ds"
    proc = subprocess.Popen([*TIPSEG, "synth", str(out), "--preset", "tiny", "--frames", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    stopped = False
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list(tmp_path.glob(".ds.partial-*/*/left/*.png")):
            time.sleep(0.2)
        assert list(tmp_path.glob(".ds.partial-*/*/left/*.png")), "generation never started writing"
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("tipseg synth still ran 60 s after SIGTERM to its process group (group killed)")
        stopped = True
    finally:  # never hang the suite: on any error the process group goes; the error itself surfaces unchanged
        if not stopped:  # (after a clean stop the group is left alone: the check below looks for stray workers)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode != 0
    assert not out.exists() and not validate_dataset(out).ok
    time.sleep(0.5)
    # what may stay: the finished procedures of the partial folder, kept for a rerun (none, this early)
    for name in _leftovers(tmp_path):
        assert name.startswith(".ds.partial-"), name
        assert all((p / ".complete").is_file() for p in (tmp_path / name).iterdir() if not p.name.startswith("."))
    deadline = time.time() + 30  # no worker outlives the main process (the resource tracker ends on its own)
    while time.time() < deadline and group_alive(proc.pid):
        time.sleep(0.2)
    assert not group_alive(proc.pid), "a process of the group outlived tipseg synth"
