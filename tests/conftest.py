"""Shared fixtures: a `tiny` synthetic dataset (2 procedures x 3 frames, 320x240) and an entry-point runner."""

from __future__ import annotations

import sys

import pytest

from tipseg.config import SYNTH_PRESETS, SynthConfig, load_config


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
