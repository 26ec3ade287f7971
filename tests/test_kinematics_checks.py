"""`tipseg validate` catches the kinematics mistakes real logs make (issue 9, item 2)."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
import yaml


def _corrupt(src, dst, change):
    """Copy the dataset and rewrite the first procedure's kinematics.csv rows with ``change(row) -> row``."""
    shutil.copytree(src, dst)
    proc = yaml.safe_load((dst / "dataset.yaml").read_text())["procedures"][0]
    path = dst / proc / "kinematics.csv"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    fields = list(rows[0])
    rows = [change(dict(r)) for r in rows]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return path


def _mm(r):
    for k in ("x", "y", "z"):  # the camera's too: a whole log in millimetres
        r[k] = str(1000 * float(r[k]))
    return r


def _w_first(r):
    r["qx"], r["qy"], r["qz"], r["qw"] = r["qw"], r["qx"], r["qy"], r["qz"]
    return r


def _degrees(r):
    if r["jaw"]:
        r["jaw"] = str(np.rad2deg(float(r["jaw"])) + 5.0)
    return r


def _swapped_parts(r):
    r["part"] = {"wrist": "tip", "tip": "wrist"}.get(r["part"], r["part"])
    if r["part"] == "wrist":
        r["jaw"] = ""
    return r


def _camera_turned(r):
    if r["arm"] == "camera":  # 1 m up, looking further up: every tip (within 0.2 m of the origin) behind it
        r["qx"], r["qy"], r["qz"], r["qw"] = "0.0", "0.0", "0.0", "1.0"
        r["x"], r["y"], r["z"] = "0.0", "0.0", "1.0"
    return r


@pytest.mark.parametrize("change,needles", [
    (_mm, ["m from the camera", "millimetres", "divide x, y, z by 1000"]),
    (_w_first, ["w-first order", "qx, qy, qz, qw"]),
    (_degrees, ["degrees? (jaw is in radians)"]),
    (_swapped_parts, ["do not follow", "wrist to tip"]),
    (_camera_turned, ["the camera sees none of the instruments"]),
])
def test_validate_names_the_mistake_file_and_line(change, needles, tiny_dataset, tmp_path, tipseg_main):
    path = _corrupt(tiny_dataset, tmp_path / "bad", change)
    code, out, err = tipseg_main("validate", tmp_path / "bad")
    text = out + err
    assert code == 2, text
    assert f"{path}:" in text, text  # file and line
    for n in needles:
        assert n in text, text


def test_the_synthetic_data_passes_the_kinematics_checks(tiny_dataset, tipseg_main):
    code, _, err = tipseg_main("validate", tiny_dataset)
    assert code == 0, err


def test_a_render_without_any_instrument_pixel_is_an_error(tiny_dataset, tmp_path, tipseg_main):
    _corrupt(tiny_dataset, tmp_path / "bad", _camera_turned)
    proc = yaml.safe_load((tmp_path / "bad" / "dataset.yaml").read_text())["procedures"][0]
    code, _, err = tipseg_main("render", tmp_path / "bad", "--out", tmp_path / "r", "-p", proc)
    assert code == 2 and "no frame shows any instrument pixel" in err, err
