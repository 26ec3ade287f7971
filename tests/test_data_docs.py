"""The worked example of docs/data-format.md runs as written."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "data-format.md"


def test_worked_example_runs(tmp_path):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.DOTALL)
    assert len(blocks) >= 2
    script = tmp_path / "example.py"
    script.write_text("\n".join(blocks))
    res = subprocess.run([sys.executable, str(script)], check=False, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    out = res.stdout.splitlines()
    assert out[0] == "tiny ['porcine_distal_gastrectomy'] ('psm1',) 2 80"
    assert out[1] == "(60, 80, 3) (60, 80) [0, 1, 2, 3] [-1, 0]"
    assert out[-1] == "['cadaver_fundoplication', 'cadaver_tme']"
