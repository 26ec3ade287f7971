"""The worked example of docs/data-format.md runs as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "data-format.md"


def _run_worked_example(tmp_path):
    """Run the page's python blocks with their temporary folder under ``tmp_path``; returns (result, folder)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    assert len(blocks) >= 2
    script = tmp_path / "example.py"
    script.write_text("\n".join(blocks))
    temp = tmp_path / "temp"
    temp.mkdir()
    res = subprocess.run([sys.executable, str(script)], check=False, capture_output=True, text=True, timeout=120,
                         cwd=tmp_path, env={**os.environ, "TMPDIR": str(temp)})
    return res, temp


def test_worked_example_runs(tmp_path):
    res, _ = _run_worked_example(tmp_path)
    assert res.returncode == 0, res.stderr
    out = res.stdout.splitlines()
    assert out[0] == "tiny ['porcine_distal_gastrectomy'] ('psm1',) 2 80"
    assert out[1] == "(60, 80, 3) (60, 80) [0, 1, 2, 3] [-1, 0]"
    assert out[-1] == "['cadaver_fundoplication', 'cadaver_tme']"


def _assert_validates(root, tipseg_main) -> None:
    code, out, err = tipseg_main("validate", root)
    assert code == 0, out + err
    assert out.startswith("dataset ") and not err.strip(), out + err  # the summary only: no problem line


def test_the_worked_examples_datasets_pass_validate(tmp_path, tipseg_main):
    res, temp = _run_worked_example(tmp_path)
    assert res.returncode == 0, res.stderr
    (tiny,) = temp.glob("*/tiny")
    _assert_validates(tiny, tipseg_main)
    _assert_validates(tiny.parent / "parallel", tipseg_main)


def test_the_example_dataset_passes_validate(tmp_path, tipseg_main):
    from tipseg.data.example import write_example_dataset

    _assert_validates(write_example_dataset(tmp_path / "ex"), tipseg_main)
