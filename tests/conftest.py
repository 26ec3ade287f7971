"""Shared fixtures: a `tiny` synthetic dataset (2 procedures x 3 frames, 320x240) and an entry-point runner."""

from __future__ import annotations

import sys

import pytest

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config


def _untracked_in_repo() -> set[str] | None:
    """Untracked, not ignored paths of the repository (None outside a git checkout)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=normal"], cwd=root,
                             capture_output=True, text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {line[3:] for line in out.splitlines() if line.startswith("?? ")}


@pytest.fixture(scope="session", autouse=True)
def _tests_write_nothing_into_the_repository():
    """A test that writes a relative path lands in the repository (a stray ``kk/`` appeared once): fail."""
    before = _untracked_in_repo()
    yield
    after = _untracked_in_repo()
    if before is not None and after is not None:
        new = sorted(after - before)
        assert not new, f"the tests left files in the repository: {new}"


@pytest.fixture(autouse=True)
def _allow_dirty_tree(monkeypatch):
    """Tests run on working trees with uncommitted changes: `tipseg cv` would refuse them (a benchmark must
    record a clean commit). Tests of that refusal unset this themselves."""
    monkeypatch.setenv("TIPSEG_ALLOW_DIRTY", "1")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from tipseg.synth.generator import generate

    root = tmp_path_factory.mktemp("tiny-data") / "tiny"
    generate(root, load_config(SynthConfig, SYNTH_PRESETS["tiny"].model_dump() | {"workers": 1}), progress=False)
    return root


@pytest.fixture()
def tipseg_main(monkeypatch, capsys):
    """Run ``tipseg ARGS`` through the entry point ``main()``: returns (exit code, stdout, stderr)."""
    from tipseg.cli import main

    def run(*args: str) -> tuple[int, str, str]:
        monkeypatch.setattr(sys, "argv", ["tipseg", *map(str, args)])
        code = 0
        try:
            main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        out, err = capsys.readouterr()
        return code, out, err

    return run
