"""`tipseg import endovis` on a fixture written in the EndoVis 2017 release layout (issue 9)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tipseg.data import read_dataset, validate_dataset
from tipseg.data.importers.endovis import CONTENT_BOX, read_part_mask
from tipseg.inference.predict import ENDOVIS_VALUES

FAST = ("--preset", "tiny", "--epochs", "1", "--max-batches", "1")


def _write_release(root, n_datasets=2, n_frames=2, bad_value=None):
    """instrument_dataset_N/{left,right}_frames/frameNNN.png (1920x1080, black outside the 1280x1024 content)
    and ground_truth/{Left_Prograsp_Forceps,Maryland_Bipolar_Forceps,Other}_labels/frameNNN.png (10/20/30)."""
    x0, y0, w, h = CONTENT_BOX
    expected = {}
    rng = np.random.default_rng(0)
    for d in range(1, n_datasets + 1):
        folder = root / f"instrument_dataset_{d}"
        for sub in ("left_frames", "right_frames", "ground_truth/Left_Prograsp_Forceps_labels",
                    "ground_truth/Maryland_Bipolar_Forceps_labels", "ground_truth/Other_labels"):
            (folder / sub).mkdir(parents=True)
        for k in range(n_frames):
            name = f"frame{k:03d}.png"
            img = np.zeros((1080, 1920, 3), np.uint8)
            img[y0:y0 + h, x0:x0 + w] = rng.integers(60, 200, (h, w, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / "left_frames" / name), img)
            cv2.imwrite(str(folder / "right_frames" / name), img[:, ::-1])
            a = np.zeros((1080, 1920), np.uint8)  # instrument 0: shaft, wrist, claspers left to right
            a[400:500, x0 + 100 + 10 * k: x0 + 400] = 10
            a[400:500, x0 + 400: x0 + 500] = 20
            a[420:480, x0 + 500: x0 + 600] = 30
            b = np.zeros((1080, 1920), np.uint8)  # instrument 1, overlapping instrument 0's shaft with its tip
            b[300:600, x0 + 800: x0 + 1000] = 10
            b[450:520, x0 + 300: x0 + 380] = 30
            if bad_value is not None:
                b[700:710, x0 + 50: x0 + 60] = bad_value
            other = np.zeros((1080, 1920), np.uint8)
            other[800:900, x0 + 100: x0 + 200] = 10
            for sub, m in (("Left_Prograsp_Forceps_labels", a), ("Maryland_Bipolar_Forceps_labels", b),
                           ("Other_labels", other)):
                cv2.imwrite(str(folder / "ground_truth" / sub / name), m)
            ours = np.maximum(a, b)[y0:y0 + h, x0:x0 + w] // 10
            inst = np.where(b[y0:y0 + h, x0:x0 + w] > a[y0:y0 + h, x0:x0 + w], 1, np.where(ours > 0, 0, -1))
            expected[(folder.name, f"{k:06d}")] = (ours.astype(np.uint8), inst)
    return expected


def test_endovis_release_becomes_a_valid_image_only_dataset(tmp_path, tipseg_main):
    expected = _write_release(tmp_path / "release")
    code, out, err = tipseg_main("import", "endovis", tmp_path / "release", "--out", tmp_path / "ds", "--fps", "2")
    assert code == 0, err
    assert "2 image-only procedure(s), 4 frames" in out and "skipped Other_labels" in err
    ds = read_dataset(tmp_path / "ds")
    assert list(ds.procedures) == ["instrument_dataset_1", "instrument_dataset_2"]
    report = validate_dataset(tmp_path / "ds")
    assert report.ok, report.problems
    assert any("image-only" in n for n in report.notes)
    proc = ds.procedures["instrument_dataset_1"]
    assert not proc.has_kinematics and (proc.camera_left.width, proc.camera_left.height) == (1280, 1024)
    assert [r.timestamp_s for r in proc.frames] == [0.0, 0.5]
    for i, rec in enumerate(proc.frames):
        want, want_inst = expected[(proc.name, rec.frame_id)]
        frame = proc.load_frame(i)
        assert frame.kinematics is None and frame.left.shape == (1024, 1280, 3) and frame.right is not None
        exact, inst = proc.load_mask(i)
        np.testing.assert_array_equal(exact, want)  # shaft 10 -> 1, wrist 20 -> 2, claspers 30 -> 3; Other left out
        np.testing.assert_array_equal(inst, want_inst)
        for part in (1, 2, 3):  # the LabelMe polygons trace the same parts
            a, b = frame.labels == part, want == part
            assert (a & b).sum() / (a | b).sum() > 0.95
    doc = json.loads(proc.frames[0].label.read_text())
    assert {s["label"] for s in doc["shapes"]} == {"base", "wrist", "tip"}


def test_instrument_folders_without_the_labels_suffix_are_imported(tmp_path, tipseg_main):
    """The release's videos 6 and 7 name some mask folders without ``_labels`` (``Prograsp_Forceps/``): they are
    instruments like the others, not silently dropped."""
    expected = _write_release(tmp_path / "release", n_datasets=1, n_frames=1)
    gt = tmp_path / "release" / "instrument_dataset_1" / "ground_truth"
    (gt / "Maryland_Bipolar_Forceps_labels").rename(gt / "Maryland_Bipolar_Forceps")
    code, _, err = tipseg_main("import", "endovis", tmp_path / "release", "--out", tmp_path / "ds")
    assert code == 0, err
    proc = read_dataset(tmp_path / "ds").procedures["instrument_dataset_1"]
    exact, inst = proc.load_mask(0)
    want, want_inst = expected[("instrument_dataset_1", "000000")]
    np.testing.assert_array_equal(exact, want)
    np.testing.assert_array_equal(inst, want_inst)


def test_a_predicted_endovis_mask_reads_back_as_the_same_labels(tmp_path):
    """``predict --format endovis`` writes ENDOVIS_VALUES[labels]; the importer maps it back to our ids."""
    labels = np.array([[0, 1, 2, 3], [3, 2, 1, 0]], np.uint8)
    path = tmp_path / "mask.png"
    cv2.imwrite(str(path), ENDOVIS_VALUES[labels])
    assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).tolist() == [[0, 10, 20, 30], [30, 20, 10, 0]]
    np.testing.assert_array_equal(read_part_mask(path, (4, 2)), labels)


def test_kinematics_methods_refuse_an_image_only_dataset_and_image_only_ones_train(tmp_path, tipseg_main):
    _write_release(tmp_path / "release", n_frames=2)
    assert tipseg_main("import", "endovis", tmp_path / "release", "--out", tmp_path / "ds")[0] == 0
    for verb in (("train", tmp_path / "ds", "-p", "instrument_dataset_1", "--out", tmp_path / "t"),
                 ("cv", tmp_path / "ds", "--methods", "unet", "--methods", "colleoni", "--out", tmp_path / "cv")):
        code, _, err = tipseg_main(*verb, *FAST)
        lines = [x for x in err.strip().splitlines() if x.startswith("error:")]
        assert code == 2 and len(lines) == 1 and "needs kinematics" in lines[0] and "image-only" in lines[0], err
        assert not (tmp_path / "cv" / "runs").exists()  # refused before anything trained
    code, _, err = tipseg_main("train", tmp_path / "ds", "-p", "instrument_dataset_1", "--method", "unet",
                               "--out", tmp_path / "u", *FAST)
    assert code == 0, err
    ckpt = tmp_path / "u" / "checkpoints" / "best.ckpt"
    code, _, err = tipseg_main("predict", ckpt, tmp_path / "ds", "-p", "instrument_dataset_2", "--format", "endovis",
                               "--out", tmp_path / "pred")
    assert code == 0, err
    pngs = sorted((tmp_path / "pred" / "labels").glob("*.png"))
    assert len(pngs) == 2 and set(np.unique(cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED))) <= {0, 10, 20, 30}


@pytest.mark.parametrize("case", ["bad value", "no release", "existing out"])
def test_endovis_bad_input_is_one_line(case, tmp_path, tipseg_main):
    src, out = tmp_path / "release", tmp_path / "ds"
    if case == "bad value":
        _write_release(src, 1, 1, bad_value=40)
        needles = ("unexpected mask value(s) [40]", "accepted: 0 (background), 10 (shaft)", "Maryland_Bipolar")
    elif case == "no release":
        src.mkdir()
        needles = ("no instrument_dataset_N/left_frames/", "ground_truth/<Instrument>_labels")
    else:
        _write_release(src, 1, 1)
        assert tipseg_main("import", "endovis", src, "--out", out)[0] == 0
        needles = ("a dataset already exists here",)
    code, _, err = tipseg_main("import", "endovis", src, "--out", out)
    lines = [x for x in err.strip().splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


def test_the_test_releases_combined_part_masks_are_imported(tmp_path, tipseg_main):
    """The test release's ground_truth/PartsSegmentation/ (shaft 30, wrist 100, claspers 255, 60 a tool without
    parts) is read instead of per-instrument folders; BinarySegmentation/ and TypeSegmentation/ are skipped."""
    x0, y0, w, h = CONTENT_BOX
    folder = tmp_path / "release" / "instrument_dataset_9"
    for sub in ("left_frames", "ground_truth/PartsSegmentation", "ground_truth/TypeSegmentation",
                "ground_truth/BinarySegmentation"):
        (folder / sub).mkdir(parents=True)
    img = np.zeros((1080, 1920, 3), np.uint8)
    img[y0:y0 + h, x0:x0 + w] = 120
    cv2.imwrite(str(folder / "left_frames" / "frame000.png"), img)
    m = np.zeros((1080, 1920), np.uint8)
    m[400:500, x0 + 100: x0 + 400] = 30
    m[400:500, x0 + 400: x0 + 500] = 100
    m[420:480, x0 + 500: x0 + 600] = 255
    m[800:810, x0 + 10: x0 + 20] = 60
    cv2.imwrite(str(folder / "ground_truth" / "PartsSegmentation" / "frame000.png"), m)
    for sub, v in (("TypeSegmentation", 3), ("BinarySegmentation", 255)):
        cv2.imwrite(str(folder / "ground_truth" / sub / "frame000.png"), (m > 0).astype(np.uint8) * v)
    code, _, err = tipseg_main("import", "endovis", tmp_path / "release", "--out", tmp_path / "ds")
    assert code == 0, err
    assert "skipped BinarySegmentation, TypeSegmentation" in err
    exact, _ = read_dataset(tmp_path / "ds").procedures["instrument_dataset_9"].load_mask(0)
    want = np.zeros((h, w), np.uint8)
    want[400 - y0:500 - y0, 100:400], want[400 - y0:500 - y0, 400:500], want[420 - y0:480 - y0, 500:600] = 1, 2, 3
    np.testing.assert_array_equal(exact, want)  # 60 (no parts) is background


def test_a_test_release_mask_with_another_value_names_the_accepted_ones(tmp_path, tipseg_main):
    folder = tmp_path / "release" / "instrument_dataset_9"
    (folder / "left_frames").mkdir(parents=True)
    (folder / "ground_truth" / "PartsSegmentation").mkdir(parents=True)
    cv2.imwrite(str(folder / "left_frames" / "frame000.png"), np.full((1080, 1920, 3), 100, np.uint8))
    m = np.zeros((1080, 1920), np.uint8)
    m[500:510, 600:610] = 20  # a training-release value in a test-release mask
    cv2.imwrite(str(folder / "ground_truth" / "PartsSegmentation" / "frame000.png"), m)
    code, _, err = tipseg_main("import", "endovis", tmp_path / "release", "--out", tmp_path / "ds")
    assert code != 0 and "unexpected mask value(s) [20]" in err and "100 (wrist)" in err
