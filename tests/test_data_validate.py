"""`tipseg validate`: a summary and exit 0 on a good dataset; every problem listed and exit 2 on a bad one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tipseg.cli import app
from tipseg.data import validate_dataset
from tipseg.data.example import write_example_dataset

P = "porcine_distal_gastrectomy"


@pytest.fixture()
def example(tmp_path) -> Path:
    return write_example_dataset(tmp_path / "ex", procedures=(P, "cadaver_tme"), n_frames=3)


def test_validate_good_dataset_prints_summary(example):
    res = CliRunner().invoke(app, ["validate", str(example)])
    assert res.exit_code == 0, res.output
    first = res.output.splitlines()[0]
    assert "2 procedures, 6 frames (6 labelled)" in first
    assert "arms: psm1, psm2" in first and "instrument types: large_needle_driver, maryland_bipolar_forceps" in first
    assert f"  {P}: 3 frames" in res.output


def _edit(path: Path, old: str, new: str, count: int = 1):
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, count))


def _break_everything(root: Path) -> list[str]:
    """Damage the dataset in many independent ways; returns a needle for each problem."""
    proc = root / P
    kin = proc / "kinematics.csv"
    lines = kin.read_text().splitlines()
    # line 3 = psm1 base at t=0; line 12 = a row at t=0.2
    f = lines[2].split(",")
    f[4] = "nan"
    lines[2] = ",".join(f)
    f = lines[11].split(",")
    f[7:11] = ["0.0", "0.0", "0.0", "1.5"]
    lines[11] = ",".join(f)
    kin.write_text("\n".join(lines) + "\n")
    doc = json.loads((proc / "labels" / "000001.json").read_text())
    doc["shapes"][0]["label"] = "clasper"
    doc["shapes"][1]["points"] = doc["shapes"][1]["points"][:2]
    (proc / "labels" / "000001.json").write_text(json.dumps(doc))
    _edit(proc / "labels" / "000002.json", '"imagePath": "../left/000002.png"', '"imagePath": "../../../../outside.png"')
    (proc / "left" / "000000.png").unlink()
    _edit(proc / "frames.csv", "000002,1.03", "000002,9.03")
    (root / "instruments" / "mytool").mkdir(parents=True)
    (root / "instruments" / "mytool" / "instrument.yaml").write_text(
        "name: mytool\nunits: mm\nparts: {base: base.stl, wrist: wrist.stl, tip: tip.stl}\n")
    _edit(root / "dataset.yaml", "instruments:\n", "instruments:\n  mytool: instruments/mytool\n")
    _edit(root / "cadaver_tme" / "camera.yaml", "width: 160", "width: -160")
    return [
        f"{kin}:3: x is 'nan', not a finite number",
        f"{kin}:12: quaternion (qx,qy,qz,qw)=(0.0, 0.0, 0.0, 1.5) has norm 1.500000",
        f"{proc / 'labels' / '000001.json'}: shapes[0] (label 'clasper'): unknown label",
        f"{proc / 'labels' / '000001.json'}: shapes[1] (label 'base'): a polygon needs at least 3 points, got 2",
        f"{proc / 'labels' / '000002.json'}: imagePath '../../../../outside.png' escapes the dataset folder",
        f"{proc / 'frames.csv'}:2 (frame 000000): left image {proc / 'left' / '000000.png'} does not exist",
        f"{proc / 'frames.csv'}:4 (frame 000002): no camera kinematics within 0.15 s of t=9.03",
        f"{root / 'instruments' / 'mytool' / 'base.stl'}: instruments.mytool (instruments/mytool): mesh file not found",
        f"{root / 'cadaver_tme' / 'camera.yaml'}: left.width is -160, not a positive integer",
    ]


def test_validate_lists_every_problem_with_exit_2(example):
    needles = _break_everything(example)
    res = CliRunner().invoke(app, ["validate", str(example)])
    assert res.exit_code == 2, res.output
    out = res.output.splitlines()
    for needle in needles:
        assert any(line.startswith(needle) for line in out), f"missing: {needle}\n" + "\n".join(out)
    assert len(set(out)) == len(out)  # no repeats


def test_validate_report_api_and_tolerance(example):
    _edit(example / P / "frames.csv", "000002,1.03", "000002,1.43")  # 0.23 s from the nearest row (1.2)
    rep = validate_dataset(example)
    assert not rep.ok and len(rep.problems) == 1 and "gap 0.23 s" in str(rep.problems[0])
    assert validate_dataset(example, tolerance_s=0.25).ok


def test_validate_missing_dataset_through_the_entry_point(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    res = subprocess.run([sys.executable, "-c", "from tipseg.cli import main; main()", "validate",
                          str(tmp_path / "nope")], check=False, capture_output=True, text=True, env=env, timeout=120)
    assert res.returncode == 2
    assert res.stdout.strip() == f"{tmp_path / 'nope'}: dataset folder does not exist"
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("broken", [False, True])
def test_validate_into_a_closed_pipe_keeps_its_exit_status(tiny_dataset, tmp_path, broken):
    """`tipseg validate DATASET | head` must exit as validate does (0 valid, 2 problems), not 1."""
    import shutil
    import subprocess
    import sys

    root = tiny_dataset
    if broken:
        root = tmp_path / "bad"
        shutil.copytree(tiny_dataset, root)
        next(root.glob("*/labels/*.json")).write_text("{not json")
    proc = subprocess.Popen([sys.executable, "-c", "from tipseg.cli import main; main()", "validate", str(root)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == (2 if broken else 0), err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
