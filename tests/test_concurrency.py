"""Issue 17, concurrency: result files whole or not at all, fold locks that survive reused PIDs and shared
disks, two writers of one report, JSON-lines logs torn by a kill, and provenance of a dirty tree."""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tipseg.atomic import append_jsonl, read_jsonl, write_json_atomic, write_png_atomic
from tipseg.errors import TipsegError


@contextlib.contextmanager
def file_size_limit(n_bytes: int):
    """Writes past ``n_bytes`` fail with EFBIG, as on a full disk (SIGXFSZ ignored meanwhile)."""
    old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, old_limit[1]))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*tmp*"))


# ---------------------------------------------------------------------------------------------------
# result files: temporary file + rename
# ---------------------------------------------------------------------------------------------------
def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "result.json"
    write_json_atomic(path, {"old": True})
    big = {"rows": ["x" * 100] * 1000}  # 100 kB: fails past the 4 kB limit, after the first blocks are written
    with file_size_limit(4096), pytest.raises(TipsegError, match="result.json: cannot write"):
        write_json_atomic(path, big)
    assert json.loads(path.read_text()) == {"old": True}
    assert _leftovers(tmp_path) == []


def test_save_json_of_report_keeps_the_old_file_when_the_disk_fills(tmp_path):
    from tipseg.cli import _save_json

    path = tmp_path / "bench.json"
    _save_json({"old": 1}, str(path))
    with file_size_limit(4096), pytest.raises(TipsegError):
        _save_json({"rows": ["y" * 100] * 1000}, str(path))
    assert json.loads(path.read_text()) == {"old": 1}


def test_a_failed_prediction_image_write_raises_instead_of_leaving_a_cut_png(tmp_path):
    """cv2.imwrite only returns False on a failed write; evaluate used to rename what it left."""
    from types import SimpleNamespace as NS

    import cv2

    from tipseg.engine import evaluate

    proc = NS(record=lambda idx: NS(frame_id="000001"))
    frames = NS(frames=[("p", 0)], dataset=NS(procedures={"p": proc}))
    pred = np.random.default_rng(0).integers(0, 4, (200, 200), dtype=np.uint8)  # ~40 kB as PNG
    with file_size_limit(4096), pytest.raises(TipsegError, match="000001.png: cannot write"):
        evaluate._write_prediction(tmp_path, frames, 0, pred)
    assert not (tmp_path / "000001.png").exists() and _leftovers(tmp_path) == []
    evaluate._write_prediction(tmp_path, frames, 0, pred)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "000001.png"), cv2.IMREAD_UNCHANGED), pred)


def test_an_image_opencv_cannot_encode_raises_our_error(tmp_path):
    with pytest.raises(TipsegError, match="x.png: cannot encode image"):
        write_png_atomic(tmp_path / "x.png", np.zeros((0, 0), np.uint8))


def test_per_image_rows_keep_the_old_csv_when_a_write_fails_midway(tmp_path, monkeypatch):
    import csv

    from tipseg.engine.evaluate import ROW_KEYS, write_rows

    row = dict.fromkeys(ROW_KEYS, 0.5) | {"frame_id": "a", "label": "unet", "fold": "p", "seed": 0}
    path = tmp_path / "per_image.csv"
    write_rows(path, [row])
    old = path.read_text()
    calls = []

    def boom(self, r):
        calls.append(r)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed while writing the second row
        return orig(self, r)
    orig = csv.DictWriter.writerow
    monkeypatch.setattr(csv.DictWriter, "writerow", boom)
    with pytest.raises(KeyboardInterrupt):
        write_rows(path, [row, row, row])
    assert path.read_text() == old and _leftovers(tmp_path) == []


def test_two_processes_writing_one_file_leave_one_whole_version(tmp_path):
    code = ("import sys\nfrom tipseg.atomic import write_text_atomic\n"
            "for i in range(200):\n    write_text_atomic(sys.argv[1], sys.argv[2] * 5000)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "f.txt"), c], stderr=subprocess.PIPE)
             for c in "ab"]
    errs = [p.communicate(timeout=60)[1].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert (tmp_path / "f.txt").read_text() in ("a" * 5000, "b" * 5000)
    assert _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------------
# JSON-lines logs torn by a kill
# ---------------------------------------------------------------------------------------------------
def test_a_torn_last_jsonl_line_is_ignored_on_read_and_dropped_before_the_next_append(tmp_path):
    log = tmp_path / "p.jsonl"
    append_jsonl(log, {"frame": "a"})
    with log.open("ab") as f:
        f.write(b'{"frame": "b", "ar')  # killed mid-line
    notes: list[str] = []
    assert read_jsonl(log, notes.append) == [{"frame": "a"}] and "torn last line" in notes[0]
    append_jsonl(log, {"frame": "c"}, notes.append)
    assert log.read_text() == '{"frame": "a"}\n{"frame": "c"}\n' and "dropped a torn last line" in notes[1]
    with log.open("ab") as f:
        f.write(b'{"frame": "d"}')  # whole, only its newline lost: kept
    append_jsonl(log, {"frame": "e"}, notes.append)
    assert [r["frame"] for r in read_jsonl(log)] == ["a", "c", "d", "e"] and len(notes) == 2


def test_a_bad_line_in_the_middle_of_a_jsonl_log_is_an_error_naming_the_line(tmp_path):
    log = tmp_path / "p.jsonl"
    log.write_text('{"frame": "a"}\nnot json\n{"frame": "b"}\n')
    with pytest.raises(TipsegError, match="p.jsonl: line 2 is not JSON"):
        read_jsonl(log)


# ---------------------------------------------------------------------------------------------------
# fold locks
# ---------------------------------------------------------------------------------------------------
@pytest.fixture()
def sleeper():
    p = subprocess.Popen(["sleep", "30"])
    yield p
    p.kill()
    p.wait()


def test_a_pid_only_lock_whose_pid_now_names_a_younger_process_is_taken_over(tmp_path, sleeper):
    """The old lock held only a pid: a reused pid (a live process started after the lock) skipped the fold forever."""
    from tipseg.engine.cv_runs import claim_fold as _claim

    fdir = tmp_path / "fold"
    fdir.mkdir()
    lock = fdir / ".lock"
    lock.write_text(str(sleeper.pid))
    an_hour_ago = time.time() - 3600
    os.utime(lock, (an_hour_ago, an_hour_ago))
    said: list[str] = []
    assert _claim(fdir, said.append) is None  # taken: ours now
    assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert "taking over a stale lock" in said[0] and "another process" in said[0]


def test_a_lock_with_a_live_pid_but_another_start_time_is_taken_over(tmp_path, sleeper):
    from tipseg.engine.cv_runs import claim_fold as _claim
    from tipseg.lockfile import process_start_time, this_process

    fdir = tmp_path / "fold"
    fdir.mkdir()
    start, source = process_start_time(sleeper.pid)
    assert start is not None
    rec = this_process() | {"pid": sleeper.pid, "start_time": "1.5" if source == "psutil" else "17",
                            "start_time_source": source}
    (fdir / ".lock").write_text(json.dumps(rec))
    said: list[str] = []
    assert _claim(fdir, said.append) is None
    assert json.loads((fdir / ".lock").read_text())["pid"] == os.getpid()
    assert "another process (started at another time)" in said[0]
    # the right start time: a live holder, respected
    (fdir / ".lock").write_text(json.dumps(rec | {"start_time": start}))
    holder = _claim(fdir, said.append)
    assert holder is not None and holder.state == "live" and f"pid {sleeper.pid}" in holder.describe()


def test_a_lock_of_another_host_is_respected(tmp_path):
    from tipseg.engine.cv_runs import claim_fold as _claim
    from tipseg.lockfile import this_process

    fdir = tmp_path / "fold"
    fdir.mkdir()
    rec = this_process() | {"hostname": "node17.cluster.example", "pid": 999_999}
    (fdir / ".lock").write_text(json.dumps(rec))
    holder = _claim(fdir, print)
    assert holder is not None and holder.state == "remote" and "node17.cluster.example" in holder.describe()
    assert json.loads((fdir / ".lock").read_text())["hostname"] == "node17.cluster.example"  # untouched


def test_a_lock_of_a_dead_process_or_a_previous_boot_is_taken_over(tmp_path):
    from tipseg.engine.cv_runs import claim_fold as _claim
    from tipseg.engine.cv_runs import release_fold as _release
    from tipseg.lockfile import this_process

    fdir = tmp_path / "fold"
    dead = subprocess.Popen(["true"])
    dead.wait()
    for rec, why in ((this_process() | {"pid": dead.pid}, "is gone"),
                     (this_process() | {"boot_id": "another-boot"}, "before this machine last booted")):
        fdir.mkdir(exist_ok=True)
        (fdir / ".lock").write_text(json.dumps(rec))
        said: list[str] = []
        assert _claim(fdir, said.append) is None and why in said[0]
        _release(fdir)
        assert not (fdir / ".lock").exists()
    assert socket.gethostname()


def test_a_lock_of_a_zombie_process_is_taken_over(tmp_path):
    """A holder that ended but was not reaped still answers kill(pid, 0): it must not be waited for forever."""
    from tipseg.engine.cv_runs import claim_fold as _claim
    from tipseg.lockfile import process_start_time, this_process

    zombie = subprocess.Popen(["true"])
    start, source = process_start_time(zombie.pid)
    deadline = time.time() + 10
    while Path(f"/proc/{zombie.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
        assert time.time() < deadline
        time.sleep(0.05)
    fdir = tmp_path / "fold"
    fdir.mkdir()
    (fdir / ".lock").write_text(json.dumps(this_process() | {"pid": zombie.pid, "start_time": start,
                                                              "start_time_source": source}))
    said: list[str] = []
    try:
        assert _claim(fdir, said.append) is None and "is gone" in said[0]
    finally:
        zombie.wait()


def test_an_empty_or_unreadable_fold_lock_is_taken_over_at_once(tmp_path):
    """A lock is created whole (hard link), so an empty or torn one is never being written: stale at once
    (the fold lock waited 60 s for it; the synth's lock took it over at once: one rule now)."""
    from tipseg.engine.cv_runs import claim_fold as _claim

    fdir = tmp_path / "fold"
    fdir.mkdir()
    for text in ("", "{torn", '{"hostname": "x"}'):
        (fdir / ".lock").write_text(text)
        said: list[str] = []
        assert _claim(fdir, said.append) is None, text
        assert json.loads((fdir / ".lock").read_text())["pid"] == os.getpid()
        assert "taking over a stale lock (no holder: an unreadable lock)" in said[0]
        (fdir / ".lock").unlink()


def test_a_stale_lock_replaced_after_it_was_judged_is_kept(tmp_path, sleeper, monkeypatch):
    """Between judging a lock stale and taking it over, another process may take it over and write its own:
    that fresh lock is compared with the one judged, put back and respected (it was removed, and the fold
    trained twice, when the take-over re-read the file after judging it)."""
    from tipseg import lockfile

    path = tmp_path / ".lock"
    dead = subprocess.Popen(["true"])
    dead.wait()
    path.write_text(json.dumps(lockfile.this_process() | {"pid": dead.pid}))
    start, source = lockfile.process_start_time(sleeper.pid)
    fresh = json.dumps(lockfile.this_process() | {"pid": sleeper.pid, "start_time": start,
                                                  "start_time_source": source})
    judge = lockfile.read_holder

    def judged_then_replaced(p):
        holder = judge(p)
        if holder is not None and holder.state == "stale":
            Path(p).unlink()
            Path(p).write_text(fresh)  # another process took it over meanwhile
        return holder
    monkeypatch.setattr(lockfile, "read_holder", judged_then_replaced)
    holder = lockfile.acquire(path)
    assert holder is not None and holder.state == "live" and f"pid {sleeper.pid}" in holder.describe()
    assert path.read_text() == fresh


def test_a_folder_without_hard_links_is_a_one_line_error(tmp_path, monkeypatch):
    """The lock is created by a hard link (never an empty file another process could take for stale)."""
    import errno

    from tipseg.errors import TipsegError
    from tipseg.lockfile import acquire

    def no_links(src, dst):
        raise OSError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(os, "link", no_links)
    with pytest.raises(TipsegError, match=r"\.lock: cannot write the lock file \(Operation not permitted; it needs "
                                          r"a folder that allows hard links\)$"):
        acquire(tmp_path / ".lock")
    assert list(tmp_path.iterdir()) == []


def test_only_one_of_many_processes_takes_a_stale_lock(tmp_path):
    """Take-over is race-free: of 6 processes racing for one stale lock exactly one wins."""
    fdir = tmp_path / "fold"
    fdir.mkdir()
    (fdir / ".lock").write_text(json.dumps({"pid": 999_999_9, "hostname": socket.gethostname()}))
    code = ("import sys, time\nfrom pathlib import Path\nfrom tipseg.lockfile import acquire\n"  # no torch import
            "time.sleep(max(0.0, float(sys.argv[2]) - time.time()))\n"
            "h = acquire(Path(sys.argv[1]))\nprint('won' if h is None else 'lost', flush=True)\n"
            "time.sleep(1.5)\n")
    go = time.time() + 4.0
    procs = [subprocess.Popen([sys.executable, "-c", code, str(fdir / ".lock"), str(go)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(6)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    assert sorted(o.strip() for o, _ in outs).count("won") == 1


# ---------------------------------------------------------------------------------------------------
# provenance of a dirty tree
# ---------------------------------------------------------------------------------------------------
def _repo(tmp_path: Path) -> Path:
    """A git work tree that tracks a copy of tipseg/provenance.py (git_state checks the tree tracks it)."""
    import tipseg.provenance as prov

    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    (repo / "pkg" / "provenance.py").write_text(Path(prov.__file__).read_text())
    env = os.environ | {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t"}
    for args in (["init", "-q"], ["add", "."], ["commit", "-qm", "init"]):
        subprocess.run(["git", *args], cwd=repo, check=True, env=env, capture_output=True)
    return repo


def test_provenance_of_a_dirty_tree_records_the_diff_and_a_benchmark_refuses_unless_told(tmp_path, monkeypatch):
    import tipseg.provenance as prov

    repo = _repo(tmp_path)
    monkeypatch.setattr(prov, "__file__", str(repo / "pkg" / "provenance.py"))
    monkeypatch.delenv("TIPSEG_ALLOW_DIRTY", raising=False)
    prov._git_state_cached.cache_clear()
    clean = prov.git_state()
    assert clean["dirty"] is False and len(clean["commit"]) == 40
    assert prov.require_clean_tree("tipseg cv") == clean
    # results are not code: a committed result file that changes, or a new one, leaves the tree clean
    results = repo / "docs" / "results"
    results.mkdir(parents=True)
    (results / "benchmark.log").write_text("unit 1\n")
    subprocess.run(["git", "add", "."], cwd=repo, check=True, capture_output=True)
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "r"], cwd=repo, check=True,
                   capture_output=True)
    (results / "benchmark.log").write_text("unit 1\nunit 2\n")
    (results / "config.yaml").write_text("a: 1\n")
    prov._git_state_cached.cache_clear()
    assert prov.git_state()["dirty"] is False

    (repo / "pkg" / "provenance.py").write_text("# changed\n")
    (repo / "pkg" / "new_module.py").write_text("X = 1\n")
    prov._git_state_cached.cache_clear()
    state = prov.git_state()
    assert state["dirty"] and state["changed"] == ["M\tpkg/provenance.py"] and state["untracked"] == ["pkg/new_module.py"]
    assert b"unit 2" not in prov.git_diff()
    rec = prov.provenance({}, 0, diff_dir=tmp_path / "result")
    assert rec["git_commit"].endswith("-dirty") and rec["git"]["diff_sha256"] == state["diff_sha256"]
    patch = (tmp_path / "result" / rec["git"]["diff_file"]).read_bytes()
    assert b"+# changed" in patch and b"+X = 1" in patch  # the untracked module too
    import hashlib

    assert hashlib.sha256(patch).hexdigest() == state["diff_sha256"]

    with pytest.raises(TipsegError, match="tipseg cv: the git work tree has uncommitted changes .*--allow-dirty"):
        prov.require_clean_tree("tipseg cv")
    assert prov.require_clean_tree("tipseg cv", allow_dirty=True)["dirty"]
    monkeypatch.setenv("TIPSEG_ALLOW_DIRTY", "1")
    assert prov.require_clean_tree("tipseg cv")["dirty"]
    prov._git_state_cached.cache_clear()


def test_outside_a_git_tree_that_tracks_tipseg_there_is_no_record_and_no_refusal(tmp_path, monkeypatch):
    """A tarball or wheel install (even inside a user's own dirty repository) is never refused."""
    import tipseg.provenance as prov

    repo = _repo(tmp_path)
    (repo / "venv").mkdir()
    (repo / "venv" / "provenance.py").write_text("# an installed copy, untracked\n")
    (repo / "pkg" / "provenance.py").write_text("# the user's own dirty change\n")
    monkeypatch.setattr(prov, "__file__", str(repo / "venv" / "provenance.py"))
    monkeypatch.delenv("TIPSEG_ALLOW_DIRTY", raising=False)
    prov._git_state_cached.cache_clear()
    try:
        assert prov.git_state() is None and prov.git_commit() is None
        assert prov.require_clean_tree("tipseg cv") is None
        assert prov.provenance({}, 0)["git"] is None
    finally:
        prov._git_state_cached.cache_clear()


# ---------------------------------------------------------------------------------------------------
# two `tipseg cv` processes into one output
# ---------------------------------------------------------------------------------------------------
@pytest.mark.slow  # two processes each import torch and train a tiny fold: ~170 s at a load of 8 on 2 cores
def test_two_cv_processes_into_one_output_share_the_folds_and_both_end_with_whole_tables(tiny_dataset, tmp_path):
    """Each fold is trained once, by one of them; no crash, no temporary file left, the same tables."""
    code = ("import json, sys\nfrom tipseg.config import train_config\n"
            "from tipseg.engine.cross_validation import cross_validate\n"
            "res = cross_validate(sys.argv[1], ['unet'], sys.argv[2], train_config('tiny', epochs=1), 'tiny', "
            "log=lambda m: print(m, file=sys.stderr, flush=True), limit_train_batches=1, progress=False)\n"
            "print(json.dumps(res))\n")
    out = tmp_path / "cv"
    env = os.environ | {"OMP_NUM_THREADS": "1", "TIPSEG_ALLOW_DIRTY": "1"}
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tiny_dataset), str(out)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e[-3000:] for _, e in outs]
    results = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    assert sum(r["folds_run"] for r in results) == 2  # every fold trained exactly once
    for r in results:
        assert r["folds_run"] + r["folds_skipped"] + r["folds_busy"] == 2
    assert all("Traceback" not in e for _, e in outs)
    assert len(list(out.glob("runs/unet-*/*/metrics.json"))) == 2 and not list(out.glob("runs/*/*/.lock"))
    assert _leftovers(out) == []
    rows = json.loads((out / "table1.json").read_text())["rows"]
    assert [r["label"] for r in rows] == ["unet"]
