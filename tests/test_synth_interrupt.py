"""`tipseg synth` stopped by a signal, killed, rerun, or run twice into one output (issue 17)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import group_alive

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data import DatasetWriter, validate_dataset
from tipseg.errors import TipsegError
from tipseg.geometry import default_endoscope_camera
from tipseg.lockfile import OwnerLock, process_start_time, this_process
from tipseg.synth import generator

TIPSEG = [str(Path(sys.executable).with_name("tipseg"))]
FIRST, SECOND = SYNTH_PRESETS["tiny"].procedures  # porcine_distal_gastrectomy, cadaver_tme
#: the config of every run here: tiny, one frame per procedure (the command line: --preset tiny --frames 1)
CONFIG = SYNTH_PRESETS["tiny"].model_dump() | {"frames_per_procedure": 1, "workers": 1}
CLI = ["synth", "--preset", "tiny", "--frames", "1"]


def _config(**kw) -> SynthConfig:
    return load_config(SynthConfig, CONFIG | kw)


def fingerprint(root: Path) -> str:
    """Hash of every file of a dataset; dataset.yaml without meta.provenance (its time, host and workers)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p == root / "dataset.yaml":
                doc = yaml.safe_load(data)
                doc["meta"].pop("provenance")
                data = yaml.safe_dump(doc).encode()
            h.update(str(p.relative_to(root)).encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()


def _hidden(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def _end(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """Wait for ``proc`` (its own session); on timeout kill its whole process group and fail (never hang)."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        pytest.fail(f"still running {timeout} s after the signal; process group killed; stderr: {err[-2000:]}")


def _wait_group_gone(pgid: int, timeout: float) -> None:
    """Every process of the group ends (the workers; multiprocessing's resource tracker, once its pipe closes)."""
    deadline = time.time() + timeout
    while group_alive(pgid) and time.time() < deadline:
        time.sleep(0.2)
    if group_alive(pgid):
        os.killpg(pgid, signal.SIGKILL)
        pytest.fail(f"a process of the group outlived its main process by {timeout} s (killed)")


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> str:
    """The fingerprint of an uninterrupted run."""
    root = tmp_path_factory.mktemp("reference") / "ds"
    generator.generate(root, _config(), progress=False)
    return fingerprint(root)


# --- 1. a signal to the process group while the workers wait for work --------------------------------
IDLE_WORKERS = r'''
import sys, time
from pathlib import Path
from tipseg.cli import _interrupt_on_sigterm
from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data.writer import ProcedureWriter
from tipseg.synth.generator import generate

def add_frame_then_wait(self, *a, **kw):  # the main process stops here; both workers run out of work
    Path(sys.argv[2]).write_text("")
    time.sleep(300)

ProcedureWriter.add_frame = add_frame_then_wait
_interrupt_on_sigterm()
generate(sys.argv[1], load_config(SynthConfig, SYNTH_PRESETS["tiny"].model_dump()
                                  | {"procedures": ["cadaver_tme"], "frames_per_procedure": 1, "workers": 2}),
         progress=False)
'''


def test_sigterm_to_the_group_with_idle_workers_ends_promptly(tmp_path):
    """With multiprocessing.Pool an idle worker died holding the task queue's lock and the main process
    hung in Pool.terminate() forever; now the workers ignore the signal and the main process ends them."""
    marker = tmp_path / "main-process-waits"
    proc = subprocess.Popen([sys.executable, "-c", IDLE_WORKERS, str(tmp_path / "ds"), str(marker)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.time() + 120
    while not marker.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert marker.exists(), proc.communicate()[1][-2000:]
    time.sleep(2)  # both workers started and waiting for a task
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = _end(proc, 30)
    assert proc.returncode != 0 and "KeyboardInterrupt" in err
    _wait_group_gone(proc.pid, 30)
    assert _hidden(tmp_path) == [] and not (tmp_path / "ds").exists()


# --- 2. interrupted or killed, then rerun ---------------------------------------------------------------
def _stop_after_first_procedure(monkeypatch):
    real = DatasetWriter.finish_procedure

    def finish_then_interrupt(self, name, info=None):
        real(self, name, info)
        raise KeyboardInterrupt

    monkeypatch.setattr(DatasetWriter, "finish_procedure", finish_then_interrupt)


def _count_renders(monkeypatch) -> dict[int, int]:
    calls: dict[int, int] = {}
    real_slots, real_kin = generator._task_slots, generator._task_kinematics

    def slots(job, s):
        calls[job.index] = calls.get(job.index, 0) + 1
        return real_slots(job, s)

    def kinematics(job, t_end):
        calls[job.index] = calls.get(job.index, 0) + 1
        return real_kin(job, t_end)

    monkeypatch.setattr(generator, "_task_slots", slots)
    monkeypatch.setattr(generator, "_task_kinematics", kinematics)
    return calls


def _mtimes(folder: Path) -> dict[str, int]:
    """Modification times of a procedure's files (its completion marker is removed when it is finalised)."""
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")
            if p.is_file() and p.name != ".complete"}


def test_rerun_after_an_interrupt_reuses_the_finished_procedure(tmp_path, monkeypatch, capsys, reference):
    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        _stop_after_first_procedure(m)
        with pytest.raises(KeyboardInterrupt):
            generator.generate(out, _config(), progress=False)
    (partial,) = tmp_path.glob(".ds.partial-*")
    assert _hidden(tmp_path) == [partial.name] and not out.exists()  # no lock, nothing at OUT
    assert sorted(p.name for p in partial.iterdir()) == [".finished", FIRST]  # the half-done one is gone
    assert f"kept 1 finished procedure(s) ({FIRST})" in capsys.readouterr().err
    kept = _mtimes(partial / FIRST)
    # what a kill could have left: a half-written procedure, a record without its folder's marker, junk,
    # and partial folders of another config and of an older version whose processes are gone
    (partial / SECOND / "left").mkdir(parents=True)
    (partial / SECOND / "left" / "000000.png").write_bytes(b"\x89PNG half")
    (partial / ".finished" / f"{SECOND}.json").write_text(json.dumps({"key": partial.name.split("-")[-1],
                                                                       "info": {"name": SECOND}}))
    (partial / ".finished" / ".x.json.tmp-1-abcd").write_text("{")
    for stale in (".ds.partial-0123456789abcdef", ".ds.partial-999999999-deadbeef"):
        (tmp_path / stale / SECOND).mkdir(parents=True)

    calls = _count_renders(monkeypatch)
    generator.generate(out, _config(), progress=False)
    assert set(calls) == {1}  # the second procedure only
    err = capsys.readouterr().err
    assert f"reusing 1 finished procedure(s) ({FIRST})" in err and err.count("removed a partial dataset") == 2
    assert _mtimes(out / FIRST) == kept  # moved into place as it was, not written again
    assert fingerprint(out) == reference
    assert validate_dataset(out).ok and _hidden(tmp_path) == []


KILL_AFTER_FIRST = r'''
import os, signal, sys
from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config
from tipseg.data import DatasetWriter
from tipseg.synth.generator import generate

real = DatasetWriter.finish_procedure
def finish_then_die(self, name, info=None):
    real(self, name, info)
    os.kill(os.getpid(), signal.SIGKILL)

DatasetWriter.finish_procedure = finish_then_die
generate(sys.argv[1], load_config(SynthConfig, SYNTH_PRESETS["tiny"].model_dump()
                                  | {"frames_per_procedure": 1, "workers": 2}), progress=False)
'''


def test_sigkill_leaves_a_partial_that_the_same_command_resumes(tmp_path, reference):
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-c", KILL_AFTER_FIRST, str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    _end(proc, 240)
    assert proc.returncode == -signal.SIGKILL
    _wait_group_gone(proc.pid, 30)  # the orphaned workers exit on their own
    (partial,) = tmp_path.glob(".ds.partial-*")
    assert sorted(_hidden(tmp_path)) == [".ds.lock", partial.name]
    (done,) = [p.stem for p in (partial / ".finished").glob("*.json")]  # the first to finish (either)
    kept = _mtimes(partial / done)

    res = subprocess.run([*TIPSEG, CLI[0], str(out), *CLI[1:], "--workers", "1"], capture_output=True, text=True,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert f"took over a stale lock (pid {proc.pid} " in res.stderr
    assert f"reusing 1 finished procedure(s) ({done})" in res.stderr
    assert _mtimes(out / done) == kept
    assert fingerprint(out) == reference
    assert _hidden(tmp_path) == []


# --- 3. two runs into one output ------------------------------------------------------------------------
def test_second_run_into_the_same_output_is_refused_and_the_first_finishes(tmp_path, tipseg_main):
    out = tmp_path / "ds"
    cam = default_endoscope_camera(64, 48, 70.0)
    with DatasetWriter(out, "first", instruments={}) as first:  # the first run, still writing
        pw = first.procedure("p1", cam, image_only=True)
        pw.add_frame(0, 0.0, np.zeros((48, 64, 3), np.uint8))
        before = _mtimes(first.path)
        code, _, err = tipseg_main(*CLI[:1], str(out), *CLI[1:])
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert err.startswith(f"error: {out}: another process is writing it (pid {os.getpid()} on "
                              f"{socket.gethostname()}, started ")
        with pytest.raises(TipsegError, match="another process is writing it"):
            generator.generate(out, _config(), progress=False)
        assert _mtimes(first.path) == before and first.path.is_dir()
    assert validate_dataset(out).ok and _hidden(tmp_path) == []


def _lock_file(tmp_path: Path, rec) -> Path:
    path = tmp_path / ".ds.lock"
    path.write_text(rec if isinstance(rec, str) else json.dumps(rec))
    return path


def test_a_lock_of_a_dead_or_reused_pid_is_stale_and_taken_over(tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait()
    zombie = subprocess.Popen(["true"])  # ended, not yet reaped (its pid still exists)
    while Path(f"/proc/{zombie.pid}/stat").read_text().split(")")[-1].split()[0] != "Z":
        time.sleep(0.01)
    me = this_process()
    other_start = "1.5" if me["start_time_source"] == "psutil" else "1"
    zombie_start, zombie_source = process_start_time(zombie.pid)
    cases = {"dead pid": me | {"pid": dead.pid},
             "zombie": me | {"pid": zombie.pid, "start_time": zombie_start, "start_time_source": zombie_source},
             "reused pid": me | {"start_time": other_start},
             "rebooted since": me | {"boot_id": "another-boot"},
             "not a lock entry": "{torn",
             "empty": "",
             "no pid": {"hostname": me["hostname"]},
             "first synth entry, dead pid": {"pid": dead.pid, "hostname": me["hostname"],
                                             "process_start": f"{me['boot_id']}:1", "started_utc": "2026-12-17"}}
    for what, rec in cases.items():
        path = _lock_file(tmp_path, rec)
        seen = []
        with OwnerLock(path, tmp_path / "ds", warn=seen.append) as lock:
            assert json.loads(path.read_text()) == lock.record and lock.record["pid"] == os.getpid(), what
            assert len(seen) == 1 and "took over a stale lock" in seen[0], what
        assert not path.exists(), what
    zombie.wait()


def test_a_live_lock_or_one_of_another_host_is_refused(tmp_path):
    me = this_process()
    for rec, name in ((me, f"pid {os.getpid()} on {me['hostname']}"),
                      (me | {"hostname": "other-host", "pid": 1}, "pid 1 on other-host")):
        path = _lock_file(tmp_path, rec)
        with pytest.raises(TipsegError, match=f"another process is writing it \\({name}, started "):
            OwnerLock(path, tmp_path / "ds").acquire()
        assert json.loads(path.read_text()) == rec  # left as it was


def test_a_worker_that_dies_is_a_one_line_error_not_a_hang():
    workers = generator._Workers(1)
    try:
        with pytest.raises(ValueError, match="invalid literal"):  # an exception in a worker is raised here
            workers.apply_async(int, ("x",)).get()
        task = workers.apply_async(os._exit, (3,))  # the worker dies (as if killed for memory)
        with pytest.raises(TipsegError, match=r"^a worker process died \(exit code 3; out of memory\?\)"):
            task.get()
    finally:
        workers.kill()
    assert workers._procs == []
