"""`tipseg calibrate` through the entry point (issue 21): it writes the calibration, its report and picture;
its errors are one line with exit 2; every verb that reads kinematics takes --calibration, and applies it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml


@pytest.fixture(scope="module")
def calibrated(tiny_dataset, tmp_path_factory):
    """A calibration of the tiny dataset's first procedure from its three labelled frames (API, as the verb)."""
    from tipseg.correction.calibration import calibrate_procedure, write_outputs
    from tipseg.data import read_dataset

    ds = read_dataset(tiny_dataset)
    proc = next(iter(ds.procedures))
    res = calibrate_procedure(ds, proc, frames=3)
    out = tmp_path_factory.mktemp("calib") / "c.calib.yaml"
    write_outputs(res, out, ds, proc)
    return out, proc, res


def _one_line_error(code, err, *words):
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error:"), (code, err)
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_calibrate_writes_the_file_report_and_picture(tiny_dataset, tmp_path, tipseg_main):
    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][1]
    out = tmp_path / "sub" / "p.calib.yaml"
    code, stdout, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", "2", "--out", out)
    assert code == 0, err
    d = yaml.safe_load(out.read_text())
    # a constant hand-eye by default: format 1, or 3 with a kinematics latency (searched by default)
    assert d["tipseg_calibration"] == (3 if "kinematics_latency_ms" in d else 1) and d["procedure"] == proc
    assert d["camera"]["sigma"] and d["latency_search"] is None  # 2 frames: fewer than latency_min_frames
    assert "camera_drift" not in d and d["drift_prior"] is None
    assert len(d["frames"]["chosen"]) == 2 and d["report"]["held_out"]["frames"] == 1  # the third frame is held out
    assert d["provenance"]["dataset_fingerprint"] == d["dataset_fingerprint"] and "git_commit" in d["provenance"]
    assert d["generator_version"] is not None
    report = out.with_name(out.name + ".report.md").read_text()
    assert "held-out" in report and "RCM check" in report and "Kinematics latency" in report
    assert "not estimated" in report
    pic = cv2.imread(str(out.with_name(out.name + ".overlay.png")))
    assert pic is not None and pic.shape[0] == 240
    assert "hand-eye correction" in stdout and "--calibration" in stdout
    # the existing file is refused without --overwrite, replaced with it
    code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", "2", "--out", out)
    _one_line_error(code, err, str(out), "exists", "--overwrite")
    code, stdout, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", "2", "--out", out,
                                    "--overwrite", "--drift")
    assert code == 0, err
    d = yaml.safe_load(out.read_text())  # with the hand-eye drift term: format 2
    assert d["tipseg_calibration"] == (3 if "kinematics_latency_ms" in d else 2), d
    assert d["camera_drift"]["beyond"] == "clamp" and d["drift_prior"], d
    assert len(d["frames"]["chosen"]) == 2 and "drifting" in stdout
    code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", "2", "--out", out,
                               "--overwrite", "--drift", "--drift-stage", "after")
    assert code == 0, err
    assert yaml.safe_load(out.read_text())["drift_prior"]["stage"] == "after"
    code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", "2", "--out", tmp_path / "x.yaml",
                               "--drift", "--drift-stage", "later")
    _one_line_error(code, err, "--drift-stage", "later")
    assert not (tmp_path / "x.yaml").exists()


def test_calibrate_errors_are_one_line(tiny_dataset, tmp_path, tipseg_main):
    proc = yaml.safe_load((tiny_dataset / "dataset.yaml").read_text())["procedures"][0]
    out = tmp_path / "c.yaml"
    code, _, err = tipseg_main("calibrate", tmp_path / "nope", "-p", proc, "--out", out)
    _one_line_error(code, err, "nope")
    code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", "no_such_procedure", "--out", out)
    _one_line_error(code, err, "no_such_procedure")
    (tmp_path / "folder").mkdir()
    code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--out", tmp_path / "folder")
    _one_line_error(code, err, "folder")
    for bad in ("0", "two"):  # a malformed value: click's usage error, exit 2
        code, _, err = tipseg_main("calibrate", tiny_dataset, "-p", proc, "--frames", bad, "--out", out)
        assert code == 2 and "--frames" in err, err
    assert not out.exists()


def test_every_verb_takes_calibration(tiny_dataset, calibrated, tmp_path, tipseg_main):
    calib, proc, res = calibrated
    code, _, err = tipseg_main("validate", tiny_dataset, "--calibration", calib)
    assert code == 0, err
    # render: the calibrated procedure's R differs from the logged one's, the other procedure's does not
    for tag, extra in (("logged", ()), ("calibrated", ("--calibration", str(calib)))):
        code, _, err = tipseg_main("render", tiny_dataset, "--out", tmp_path / tag, *extra)
        assert code == 0, err
    first = min((tmp_path / "logged" / proc).glob("*[0-9].png"))
    a, b = (cv2.imread(str(tmp_path / t / proc / first.name), cv2.IMREAD_UNCHANGED) for t in ("logged", "calibrated"))
    assert (a != b).mean() > 0.001
    other = next(p for p in (tmp_path / "logged").iterdir() if p.name != proc)
    for f in sorted(other.glob("*.png")):
        assert np.array_equal(cv2.imread(str(f), cv2.IMREAD_UNCHANGED),
                              cv2.imread(str(tmp_path / "calibrated" / other.name / f.name), cv2.IMREAD_UNCHANGED))
    # the calibrated render is the calibration applied to the logged kinematics
    code, _, err = tipseg_main("train", tiny_dataset, "-p", proc, "--out", tmp_path / "run", "--preset", "tiny",
                               "--epochs", "1", "--max-batches", "1", "--calibration", calib,
                               "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert len(list((tmp_path / "cache" / "render").iterdir())) == 1  # R cached under the calibration's key
    code, _, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", proc, "--json", "--calibration", calib,
                               "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    # evaluate read the calibrated R (the same cache key), not the logged one (it would have added a folder)
    assert len(list((tmp_path / "cache" / "render").iterdir())) == 1
    # and without the calibration it renders under another key: the logged R never stands in for the calibrated
    code, _, err = tipseg_main("evaluate", ckpt, tiny_dataset, "-p", proc, "--json", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    assert len(list((tmp_path / "cache" / "render").iterdir())) == 2
    code, _, err = tipseg_main("predict", ckpt, tiny_dataset, "-p", proc, "--out", tmp_path / "pred",
                               "--calibration", calib)
    assert code == 0, err
    assert res.calibration.digest in (tmp_path / "pred" / "predict.json").read_text()  # a calibrated input


def test_a_bad_calibration_is_one_line(tiny_dataset, calibrated, tmp_path, tipseg_main):
    calib, proc, _ = calibrated
    code, _, err = tipseg_main("render", tiny_dataset, "--out", tmp_path / "r", "--calibration", tmp_path / "none.yaml")
    _one_line_error(code, err, "none.yaml", "no such calibration file")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tipseg_calibration: 1\nprocedure: " + proc + "\ncamera: {rotation_vector_rad: [0, 0]}\n")
    code, _, err = tipseg_main("validate", tiny_dataset, "--calibration", bad)
    _one_line_error(code, err, "bad.yaml", "rotation_vector_rad")
    bad.write_text("tipseg_calibration: 3\nprocedure: " + proc + "\nkinematics_latency_ms: 5000\n")
    code, _, err = tipseg_main("validate", tiny_dataset, "--calibration", bad)
    _one_line_error(code, err, "bad.yaml", "kinematics_latency_ms")
    other = tmp_path / "other.yaml"
    d = yaml.safe_load(calib.read_text())
    other.write_text(yaml.safe_dump(d | {"procedure": "elsewhere"}))
    code, _, err = tipseg_main("render", tiny_dataset, "--out", tmp_path / "r2", "--calibration", other)
    _one_line_error(code, err, "elsewhere")
    code, _, err = tipseg_main("render", tiny_dataset, "--out", tmp_path / "r3", "--calibration", tmp_path)
    _one_line_error(code, err, "folder")
