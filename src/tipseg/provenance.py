"""Where a result came from: written next to every result file (config, seed, commit, machine, time)."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
from datetime import UTC, datetime
from pathlib import Path


def git_commit(path: str | Path | None = None) -> str | None:
    """The checked-out commit (with ``-dirty`` if the tree has changes), or None outside a git work tree."""
    cwd = Path(path) if path is not None else Path(__file__).resolve().parent

    def run(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=True)
        return done.stdout.strip()

    try:
        commit = run("rev-parse", "HEAD")
        dirty = bool(run("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}-dirty" if dirty else commit


def cpu_name() -> str:
    """The CPU model name (from /proc/cpuinfo on Linux), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(config: dict, seed: int) -> dict:
    """The record to store with a result: config, seed, git commit, hostname, CPUs, versions, UTC time."""
    import torch

    return {
        "config": config,
        "seed": seed,
        "git_commit": git_commit(),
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
