"""LabelMe JSON <-> label maps: round trip on instrument-like masks, holes, instances, bad shapes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tipseg.data import (
    ProblemLog,
    label_map_to_labelme,
    labelme_to_label_map,
    read_labelme,
    write_labelme,
)
from tipseg.errors import DataFormatError
from tipseg.overlap import iou


def instrument_scene(H: int, W: int, seed: int, n_arms: int = 2):
    """Shafts entering from the border, a wrist, two thin open jaws, a specular hole in each shaft."""
    rng = np.random.default_rng(seed)
    lab = np.zeros((H, W), np.uint8)
    ins = np.full((H, W), -1, np.int64)
    th = max(3, int(W * 0.06))
    for arm in range(n_arms):
        a = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(a), np.sin(a)])
        p1 = np.array([rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H])
        p0 = p1 + d * W
        wrist = p1 - d * W * 0.06
        strokes = [(1, p0, p1, th), (2, p1, wrist, int(th * 0.8))]
        for s in (-1, 1):
            b = a + np.pi + s * rng.uniform(0.2, 0.4)
            strokes.append((3, wrist, wrist + np.array([np.cos(b), np.sin(b)]) * W * 0.08, max(2, th // 4)))
        for lid, q0, q1, width in strokes:
            m = np.zeros((H, W), np.uint8)
            cv2.line(m, tuple(int(v) for v in q0), tuple(int(v) for v in q1), 1, width)
            lab[m > 0], ins[m > 0] = lid, arm
        centre = tuple(int(v) for v in (p1 + d * W * 0.15))
        cv2.circle(lab, centre, th // 4, 0, -1)  # hole in the shaft
    ins[lab == 0] = -1
    return lab, ins


def _has_hole(lab, lid):
    m = (lab == lid).astype(np.uint8)
    _, hier = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    return hier is not None and (hier[0][:, 3] >= 0).any()


@pytest.mark.parametrize("H,W", [(240, 320), (480, 640), (960, 1280)])
def test_round_trip_iou_on_instrument_masks(H, W):
    worst = 1.0
    for seed in range(4 if W < 1000 else 2):
        lab, ins = instrument_scene(H, W, seed)
        assert _has_hole(lab, 1), "the test scene should contain a hole"
        doc = label_map_to_labelme(lab, ins, "../left/x.png", H, W)
        assert any(s["flags"].get("hole") for s in doc["shapes"])
        lab2, ins2 = labelme_to_label_map(json.loads(json.dumps(doc)), H, W)
        for lid in (1, 2, 3):
            for arm in (0, 1):
                m = (lab == lid) & (ins == arm)
                if m.sum() >= 50:
                    worst = min(worst, iou(m, (lab2 == lid) & (ins2 == arm)))
    assert worst >= 0.97, worst


def test_exact_round_trip_without_simplification():
    lab, ins = instrument_scene(240, 320, 7, n_arms=3)
    doc = label_map_to_labelme(lab, ins, "x.png", 240, 320, epsilon=0.0, min_area=0)
    lab2, ins2 = labelme_to_label_map(doc, 240, 320)
    assert (lab2 != lab).sum() <= 2 and (ins2 != ins).sum() <= 2  # only 1-2 px specks may drop


def test_hole_keeps_other_part_and_island_inside():
    lab = np.zeros((100, 100), np.uint8)
    lab[10:90, 10:90] = 1  # base with a big hole ...
    lab[30:70, 30:70] = 0
    lab[40:60, 40:50] = 3  # ... holding a tip of another arm
    lab[45:55, 55:65] = 1  # and an island of the base itself
    ins = np.where(lab > 0, 0, -1)
    ins[lab == 3] = 1
    doc = label_map_to_labelme(lab, ins, "x.png", 100, 100)
    kinds = [(s["label"], bool(s["flags"].get("hole"))) for s in doc["shapes"]]
    assert kinds.count(("base", True)) == 1 and kinds.count(("base", False)) == 2
    for shapes in (doc["shapes"], doc["shapes"][::-1]):  # whatever order the parts come in
        d = dict(doc, shapes=[s for s in shapes if s["label"] == "tip"] + [s for s in doc["shapes"] if s["label"] != "tip"])
        lab2, ins2 = labelme_to_label_map(d, 100, 100)
        assert (lab2 == lab).all() and (ins2 == ins).all()


def test_instances_none_and_specks_dropped():
    lab = np.zeros((50, 60), np.uint8)
    lab[5:25, 5:40] = 2
    lab[40, 50] = 3  # one-pixel speck
    doc = label_map_to_labelme(lab, None, "x.png", 50, 60)
    assert [s["label"] for s in doc["shapes"]] == ["wrist"] and doc["shapes"][0]["group_id"] is None
    lab2, ins2 = labelme_to_label_map(doc, 50, 60)
    assert (lab2 == 2).sum() == 20 * 35 and (ins2 == -1).all()


def test_write_read_file_round_trip(tmp_path):
    lab, ins = instrument_scene(120, 160, 3)
    doc = label_map_to_labelme(lab, ins, "../left/a.png", 120, 160)
    (tmp_path / "labels").mkdir()
    write_labelme(tmp_path / "labels" / "a.json", doc)
    assert read_labelme(tmp_path / "labels" / "a.json") == doc
    lab2, _ = labelme_to_label_map(tmp_path / "labels" / "a.json", 120, 160, dataset_root=tmp_path)
    assert iou(lab > 0, lab2 > 0) > 0.97


def _doc(shapes, image_path="../left/a.png"):
    return {"version": "5.2.1", "shapes": shapes, "imagePath": image_path, "imageHeight": 40, "imageWidth": 40}


def _poly(label="tip", points=((1, 1), (20, 1), (20, 20)), **kw):
    return {"label": label, "points": [list(p) for p in points], "group_id": 0, "shape_type": "polygon", **kw}


@pytest.mark.parametrize("shape,needle", [
    (_poly(label="clasper"), "shapes[1] (label 'clasper'): unknown label"),
    (_poly(points=((1, 1), (5, 5))), "shapes[1] (label 'tip'): a polygon needs at least 3 points, got 2"),
    (_poly(shape_type="rectangle"), "shape_type 'rectangle' is not supported"),
    (_poly(group_id=-3), "group_id must be null or an arm index"),
    (_poly(points=((1, 1), (5, float("nan")), (8, 8))), "not all finite"),
    (_poly(label="wrist", flags={"hole": True}), "hole polygon with no outer wrist polygon"),
])
def test_bad_shapes_name_file_and_shape_index(tmp_path, shape, needle):
    path = tmp_path / "p" / "labels" / "a.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(_doc([_poly(), shape])))
    with pytest.raises(DataFormatError) as e:
        labelme_to_label_map(path, 40, 40)
    assert str(path) in str(e.value) and needle in str(e.value)


def test_collecting_log_reports_every_bad_shape_and_keeps_good_ones():
    log = ProblemLog(collect=True)
    doc = _doc([_poly(), _poly(label="jaw"), _poly(points=((0, 0),))])
    lab, _ = labelme_to_label_map(doc, 40, 40, log=log)
    assert len(log) == 2 and (lab == 3).sum() > 0
    assert "shapes[1]" in str(log.problems[0]) and "shapes[2]" in str(log.problems[1])


@pytest.mark.parametrize("image_path", ["../../../../etc/passwd", "/etc/passwd"])
def test_image_path_escaping_dataset_is_an_error(tmp_path, image_path):
    root = tmp_path / "ds"
    path = root / "proc" / "labels" / "a.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(_doc([_poly()], image_path=image_path)))
    with pytest.raises(DataFormatError, match="imagePath .* escapes the dataset folder") as e:
        labelme_to_label_map(path, 40, 40, dataset_root=root)
    assert str(path) in str(e.value)
    labelme_to_label_map(path, 40, 40)  # without a dataset root there is nothing to escape


def test_wrong_image_size_and_bad_json(tmp_path):
    with pytest.raises(DataFormatError, match="imageHeight is 40, the image is 50x30"):
        labelme_to_label_map(_doc([_poly()]), 30, 50)
    bad = tmp_path / "b.json"
    bad.write_text("{not json")
    with pytest.raises(DataFormatError, match="not valid JSON") as e:
        labelme_to_label_map(bad, 40, 40)
    assert str(bad) in str(e.value)
