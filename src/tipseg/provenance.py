"""Where a result came from: written next to every result file (config, seed, commit, machine, time).

When the git work tree has changes, the record says which files changed and the sha256 of the full diff
(``git diff HEAD`` plus untracked source files as new-file diffs), and, given a folder, writes the diff
itself beside the result (``git-diff-<sha12>.patch``), so a result from a dirty tree can be reproduced.
:func:`require_clean_tree` lets a benchmark refuse a dirty tree unless told (``--allow-dirty`` or
``TIPSEG_ALLOW_DIRTY=1``). Outside a git work tree that tracks this package (a tarball or wheel
install) there is no git record and nothing is refused. Files under :data:`RESULTS_DIR` are results, not inputs
to the code, and never make the tree dirty: a benchmark that commits each finished unit's result files (its log
among them) while the next unit runs stays clean.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import socket
import subprocess
from datetime import UTC, datetime
from pathlib import Path

from tipseg.errors import TipsegError

#: untracked files with these suffixes count as changed source (they may be imported or read as configs)
SOURCE_SUFFIXES = (".py", ".yaml", ".yml", ".toml")
#: the repository's folder of committed results (benchmark tables, logs, per-image CSVs); left out of the git state
RESULTS_DIR = "docs/results"
#: an untracked source file larger than this is named in the record but left out of the diff
UNTRACKED_MAX_BYTES = 1_000_000


def git_commit(path: str | Path | None = None) -> str | None:
    """The checked-out commit (with ``-dirty`` if the tree has changes, see :func:`git_state`), or None
    outside a git work tree that tracks this package."""
    state = git_state(path)
    if state is None:
        return None
    return f"{state['commit']}-dirty" if state["dirty"] else state["commit"]


def _git(cwd: Path, *args: str, text: bool = True):
    done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=text, timeout=30, check=True)
    return done.stdout


@functools.lru_cache(maxsize=8)
def _git_state_cached(path: str) -> tuple | None:
    cwd = Path(path)
    try:
        top = Path(_git(cwd, "rev-parse", "--show-toplevel").strip())
        # only a work tree that tracks this package: a venv inside a user's own repository is not ours
        _git(cwd, "ls-files", "--error-unmatch", str(Path(__file__).resolve()))
        commit = _git(cwd, "rev-parse", "HEAD").strip()
        code = ["--", ".", f":(exclude){RESULTS_DIR}"]  # pathspecs: everything but the results
        changed = [ln for ln in _git(top, "diff", "HEAD", "--name-status", *code).splitlines() if ln.strip()]
        diff = _git(top, "diff", "HEAD", *code, text=False)
        untracked = [ln for ln in _git(top, "ls-files", "--others", "--exclude-standard", *code).splitlines()
                     if ln.endswith(SOURCE_SUFFIXES)]
    except (OSError, subprocess.SubprocessError):
        return None
    for name in untracked:  # new files are not in `git diff HEAD`: add them as new-file diffs
        f = top / name
        try:
            if f.stat().st_size > UNTRACKED_MAX_BYTES:
                continue
            done = subprocess.run(["git", "diff", "--no-index", "--", "/dev/null", name], cwd=top,
                                  capture_output=True, timeout=30, check=False)
            diff += done.stdout  # exit code 1 means "differs"
        except (OSError, subprocess.SubprocessError):
            continue
    return commit, tuple(changed), tuple(untracked), diff


def git_state(path: str | Path | None = None) -> dict | None:
    """The work tree's commit and changes, or None outside a git work tree that tracks this package.

    ``dirty``: tracked files differ from HEAD or untracked source files exist. ``changed``: ``git diff
    HEAD --name-status`` lines; ``untracked``: untracked source files; ``diff_sha256`` / ``diff_bytes``: of
    the full diff (:func:`git_diff`). Read once per process (the code that runs is what was imported).
    """
    cwd = Path(path) if path is not None else Path(__file__).resolve().parent
    got = _git_state_cached(str(cwd))
    if got is None:
        return None
    commit, changed, untracked, diff = got
    dirty = bool(changed or untracked)
    state = {"commit": commit, "dirty": dirty}
    if dirty:
        state |= {"changed": list(changed[:200]), "changed_count": len(changed), "untracked": list(untracked[:50]),
                  "diff_sha256": hashlib.sha256(diff).hexdigest(), "diff_bytes": len(diff)}
    return state


def git_diff(path: str | Path | None = None) -> bytes:
    """The full diff of the work tree against HEAD (empty when clean or outside git)."""
    cwd = Path(path) if path is not None else Path(__file__).resolve().parent
    got = _git_state_cached(str(cwd))
    return b"" if got is None else got[3]


def save_diff(folder: str | Path, state: dict | None = None) -> str | None:
    """Write the work tree's diff to ``folder/git-diff-<sha12>.patch`` (when dirty); returns the file name."""
    state = git_state() if state is None else state
    if not state or not state.get("dirty"):
        return None
    from tipseg.atomic import write_bytes_atomic

    name = f"git-diff-{state['diff_sha256'][:12]}.patch"
    path = Path(folder) / name
    if not path.is_file():
        Path(folder).mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(path, git_diff())
    return name


def dirty_allowed(flag: bool = False) -> bool:
    """True when told to run from a dirty tree: ``flag`` (``--allow-dirty``) or ``TIPSEG_ALLOW_DIRTY=1``."""
    return flag or os.environ.get("TIPSEG_ALLOW_DIRTY", "").strip().lower() in ("1", "true", "yes")


def require_clean_tree(what: str, allow_dirty: bool = False) -> dict | None:
    """Refuse (TipsegError) to make a benchmark result from a work tree with uncommitted changes, unless
    :func:`dirty_allowed`; outside git nothing is refused. Returns :func:`git_state`."""
    state = git_state()
    if state and state["dirty"] and not dirty_allowed(allow_dirty):
        files = [ln.split("\t")[-1] for ln in state["changed"]] + state["untracked"]
        shown = ", ".join(files[:5]) + (f" and {len(files) - 5} more" if len(files) > 5 else "")
        raise TipsegError(f"the git work tree has uncommitted changes ({shown}); commit them so the result "
                          f"can be reproduced, or pass --allow-dirty (or set TIPSEG_ALLOW_DIRTY=1): the diff is then "
                          f"recorded with the result", what)
    return state


def cpu_name() -> str:
    """The CPU model name (from /proc/cpuinfo on Linux), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(config: dict, seed: int, diff_dir: str | Path | None = None) -> dict:
    """The record to store with a result: config, seed, git commit (and, from a dirty tree, the changed
    files and the diff's sha256; the diff itself goes to ``diff_dir`` when given), hostname, CPUs,
    versions, UTC time."""
    import torch

    state = git_state()
    if state and state.get("dirty") and diff_dir is not None:
        state = state | {"diff_file": save_diff(diff_dir, state)}
    return {
        "config": config,
        "seed": seed,
        "git_commit": git_commit(),
        "git": state,
        "hostname": socket.gethostname(),
        "cpu_count": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),  # > cpu_count: other work shared the CPUs
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "cpu": cpu_name(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "time_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }
