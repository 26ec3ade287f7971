"""The repository itself: nothing a clone holds may point outside it, and defaults that need data make it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_no_tracked_symlink_points_outside_the_clone():
    try:
        listing = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    links = [line.split("\t", 1)[1] for line in listing.splitlines() if line.startswith("120000 ")]
    outside = [p for p in links if not (ROOT / p).resolve().is_relative_to(ROOT)]
    assert not outside, f"tracked symlinks that point outside the clone: {outside}"
    dangling = [p for p in links if not (ROOT / p).exists()]
    assert not dangling, f"tracked symlinks that dangle: {dangling}"


def test_default_dataset_is_synthesised_once_when_missing(tmp_path):
    from tipseg.bench.correction import default_dataset

    path = tmp_path / "data" / "tiny"
    assert default_dataset(path, preset="tiny") == path
    yaml = path / "dataset.yaml"
    assert yaml.is_file()
    stamp = yaml.stat().st_mtime_ns
    default_dataset(path, preset="tiny")  # reused, not regenerated
    assert yaml.stat().st_mtime_ns == stamp


def test_default_dataset_refuses_a_foreign_folder(tmp_path):
    from tipseg.bench.correction import default_dataset
    from tipseg.errors import TipsegError

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(TipsegError, match="holds no dataset.yaml"):
        default_dataset(tmp_path, preset="tiny")
    assert (tmp_path / "notes.txt").read_text() == "mine"
