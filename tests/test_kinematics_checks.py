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


# the view check uses the instrument's wrist and tip geometry, not only the tip frame's origin (the jaw hinge)
_CAM_SIZE = (80, 60)


def _arm_at(hinge, shaft_dir):
    """FK part poses of a needle driver whose tip frame origin (the hinge) is at ``hinge`` (camera frame,
    the camera at the origin) and whose shaft, with straight wrist, points along ``shaft_dir``."""
    from tipseg.instruments import PSMJoints, forward_kinematics
    from tipseg.instruments.kinematics import WRIST_LINK_A
    from tipseg.instruments.scene import insertion_to_reach, rcm_towards

    d = np.asarray(shaft_dir, float) / np.linalg.norm(shaft_dir)
    wrist = np.asarray(hinge, float) - WRIST_LINK_A * d
    rcm = rcm_towards(wrist - 0.08 * d, wrist)
    parts = forward_kinematics(PSMJoints(insertion=insertion_to_reach(rcm, wrist), jaw=0.3), rcm)
    assert np.allclose(parts["tip"].position, hinge, atol=1e-6)
    return parts


def _view_dataset(root, arms):
    from tipseg.data import DatasetWriter
    from tipseg.geometry import PinholeCamera, Pose

    w, h = _CAM_SIZE
    cam = PinholeCamera(fx=100.0, fy=100.0, cx=w / 2, cy=h / 2, width=w, height=h)
    with DatasetWriter(root, name="view", instruments={"large_needle_driver": "builtin:large_needle_driver"}) as dw:
        pw = dw.procedure("cadaver_tme", camera_left=cam)
        for k in range(3):
            pw.add_kinematics(0.2 * k, "camera", "endoscope", "camera", Pose.identity())
            for name, parts in arms.items():
                for part, pose in parts.items():
                    pw.add_kinematics(0.2 * k, name, "large_needle_driver", part, pose, 0.3 if part == "tip" else None)
        pw.add_frame(0, 0.0, np.full((h, w, 3), 128, np.uint8))
        pw.close()
    return cam


# the hinge 3 px left of the image (x = -0.043 m at 0.1 m depth, fx 100, 80 px wide), jaws pointing right
_JAWS_IN = ((-0.043, 0.0, 0.1), (1.0, 0.0, 0.0))
_FAR_OUT = ((-0.15, 0.0, 0.1), (1.0, 0.0, 0.0))  # 110 px left of the image: the whole tool outside
_IN = ((0.0, 0.0, 0.1), (0.0, 0.3, 1.0))


def test_an_arm_whose_hinge_is_outside_but_jaws_inside_the_image_is_in_view(tmp_path, tipseg_main):
    from tipseg.config import RenderConfig
    from tipseg.data import read_dataset
    from tipseg.instruments import builtin_model
    from tipseg.render import KinematicsRenderer

    cam = _view_dataset(tmp_path / "ds", {"psm1": _arm_at(*_JAWS_IN)})
    u = cam.fx * _JAWS_IN[0][0] / _JAWS_IN[0][2] + cam.cx
    assert u < 0  # the hinge projects outside the image ...
    frame = read_dataset(tmp_path / "ds").procedures["cadaver_tme"].load_frame(0)
    res = KinematicsRenderer(RenderConfig(decimation=1, scale=1)).render_frame(
        cam, frame.kinematics, {"large_needle_driver": builtin_model("large_needle_driver")})
    assert (res.labels == 3).sum() >= 10  # ... and the jaws render inside it (measured: 20 px)
    code, out, err = tipseg_main("validate", tmp_path / "ds")
    assert code == 0, out + err
    assert "never in view" not in out + err and "sees none" not in out + err


def test_an_arm_entirely_outside_the_image_is_still_never_in_view(tmp_path, tipseg_main):
    _view_dataset(tmp_path / "ds", {"psm1": _arm_at(*_IN), "psm2": _arm_at(*_FAR_OUT)})
    code, out, err = tipseg_main("validate", tmp_path / "ds")
    text = out + err
    assert code == 2, text
    assert "arm psm2 is never in view" in text and "psm1" not in text, text
    _view_dataset(tmp_path / "alone", {"psm2": _arm_at(*_FAR_OUT)})
    code, out, err = tipseg_main("validate", tmp_path / "alone")
    assert code == 2 and "the camera sees none of the instruments" in out + err, out + err


def test_the_view_points_cover_the_open_jaws():
    from tipseg.data.kinematics_checks import view_points
    from tipseg.instruments import builtin_model

    pts = view_points(builtin_model("maryland_bipolar_forceps"))
    assert set(pts) == {"wrist", "tip"} and all(p.shape == (27, 3) for p in pts.values())
    assert pts["tip"][:, 2].max() >= 0.0115  # the 12 mm jaws
    assert pts["tip"][:, 1].max() > 0.005  # opened to 80 degrees: 12 mm * sin(40) = 7.7 mm across
