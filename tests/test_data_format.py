"""Dataset writer/reader: round trip, atomic writes, worker processes, and bad input."""

from __future__ import annotations

import multiprocessing as mp
import shutil

import numpy as np
import pytest
import yaml

from tipseg.data import DatasetWriter, ProcedureWriter, read_dataset
from tipseg.data.example import (
    EXAMPLE_INSTRUMENTS,
    write_example_dataset,
    write_example_procedure,
)
from tipseg.errors import DataFormatError, TipsegError
from tipseg.geometry import PinholeCamera, Pose
from tipseg.overlap import iou

CAM = PinholeCamera(100.0, 100.0, 40.0, 30.0, 80, 60)
INSTR = {"lnd": "builtin:large_needle_driver"}


def _arm_rows(pw, t, arm="psm1", parts=("base", "wrist", "tip")):
    pw.add_kinematics(t, "camera", "endoscope", "camera", Pose((0.0, 0.0, -0.05)))
    for p in parts:
        pw.add_kinematics(t, arm, "lnd", p, Pose((0.01, 0.0, 0.1 + t)), jaw=0.25 if p == "tip" else None)


def _labels():
    lab = np.zeros((60, 80), np.uint8)
    lab[10:40, 5:35] = 1
    lab[40:50, 5:35] = 2
    lab[50:58, 10:30] = 3
    lab[20:30, 15:25] = 0  # a hole
    return lab, np.where(lab > 0, 0, -1)


def _leftovers(parent, name):
    return [p.name for p in parent.iterdir() if p.name.startswith(f".{name}.")]


def test_round_trip(tmp_path):
    root = tmp_path / "ds"
    rng = np.random.default_rng(0)
    left = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    right = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    lab, ins = _labels()
    T = Pose((0.005, 0.0, 0.0))
    with DatasetWriter(root, name="tiny", instruments=INSTR, meta={"seed": 3}) as dw:
        pw = dw.procedure("cadaver_tme", camera_left=CAM, camera_right=CAM, T_left_right=T)
        for t in (0.0, 0.2, 0.4):
            _arm_rows(pw, t)
        assert pw.add_frame(7, 0.21, left, right, lab, ins) == "000007"
        pw.add_frame("b", 0.39, left)
        # not closed by hand: DatasetWriter closes it
    assert not _leftovers(tmp_path, "ds")
    meta = yaml.safe_load((root / "dataset.yaml").read_text())
    assert meta["parts"] == ["base", "wrist", "tip"] and meta["procedures"] == ["cadaver_tme"]
    ds = read_dataset(root)
    assert ds.name == "tiny" and ds.instruments == INSTR and ds.meta == {"seed": 3}
    proc = ds.procedures["cadaver_tme"]
    assert proc.camera_left == CAM and proc.camera_right == CAM
    np.testing.assert_allclose(proc.T_left_right, T.matrix)
    assert [f.frame_id for f in proc.frames] == ["000007", "b"] and proc.arms == ("psm1",)
    fr = proc.load_frame("000007")
    assert fr.frame_id == "000007" and fr.timestamp_s == 0.21 and fr.procedure == "cadaver_tme"
    assert (fr.left == left).all() and (fr.right == right).all()
    assert iou(fr.labels == 1, lab == 1) > 0.97 and (fr.instances[fr.labels > 0] == 0).all()
    assert fr.kinematics.arms["psm1"].timestamp_s == 0.2 and fr.kinematics.arms["psm1"].jaw == 0.25
    np.testing.assert_allclose(fr.kinematics.camera.position, [0, 0, -0.05])
    exact, arm = proc.load_mask(0)
    assert (exact == lab).all() and (arm == ins).all()
    fb = proc.load_frame(1)
    assert fb.right is None and fb.labels is None and fb.instances is None and proc.load_mask("b") is None
    assert proc.frame_kinematics(0.41, 0.05).arms["psm1"].timestamp_s == 0.4
    with pytest.raises(TipsegError, match="no frame 'zz'"):
        proc.load_frame("zz")


def test_kinematics_are_parsed_once_per_procedure(tmp_path):
    ds = read_dataset(write_example_dataset(tmp_path / "ex"))
    proc = next(iter(ds.procedures.values()))
    assert proc.kinematics is proc.kinematics
    assert proc.load_frame(0).kinematics.arms.keys() == {"psm1", "psm2"}


def test_exception_in_with_block_leaves_nothing(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError), DatasetWriter(root, name="x", instruments=INSTR) as dw:
        pw = dw.procedure("p", camera_left=CAM)
        _arm_rows(pw, 0.0)
        pw.add_frame(0, 0.0, np.zeros((60, 80, 3), np.uint8))
        raise RuntimeError("generator crashed")
    assert not root.exists() and not _leftovers(tmp_path, "ds")


def test_incomplete_row_set_fails_at_close_and_leaves_nothing(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(DataFormatError, match="lacks the tip row"):
        with DatasetWriter(root, name="x", instruments=INSTR) as dw:
            _arm_rows(dw.procedure("p", camera_left=CAM), 0.0, parts=("base", "wrist"))
    assert not root.exists() and not _leftovers(tmp_path, "ds")


def test_refuses_existing_dataset_unless_overwrite(tmp_path):
    root = write_example_dataset(tmp_path / "ds", procedures=("a",), n_frames=1)
    with pytest.raises(TipsegError, match="already exists"):
        with DatasetWriter(root, name="y", instruments=INSTR):
            pass
    write_example_dataset(root, procedures=("b",), n_frames=1, overwrite=True)
    assert list(read_dataset(root).procedures) == ["b"] and not (root / "a").exists()
    assert not _leftovers(tmp_path, "ds")


def test_never_replaces_a_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "thesis.tex").write_text("precious")
    with pytest.raises(TipsegError, match="not empty and holds no dataset.yaml"):
        write_example_dataset(tmp_path / "home", overwrite=True)
    assert (tmp_path / "home" / "thesis.tex").read_text() == "precious"
    (tmp_path / "empty").mkdir()
    write_example_dataset(tmp_path / "empty", n_frames=1)  # an empty folder is fine
    assert (tmp_path / "empty" / "dataset.yaml").is_file()


def _worker(folder: str, seed: int) -> str:
    cam = PinholeCamera(60.0, 60.0, 40.0, 30.0, 80, 60)
    with ProcedureWriter(folder, camera_left=cam, instrument_types=EXAMPLE_INSTRUMENTS) as pw:
        write_example_procedure(pw, n_frames=2, seed=seed, stereo=False)
    return folder


def test_procedures_from_worker_processes(tmp_path):
    root = tmp_path / "ds"
    names = ["cadaver_fundoplication", "cadaver_prostatectomy"]
    with DatasetWriter(root, name="par", instruments=EXAMPLE_INSTRUMENTS) as dw:
        with mp.get_context("fork").Pool(2) as pool:
            pool.starmap(_worker, [(str(dw.procedure_folder(n)), i) for i, n in enumerate(names)])
    ds = read_dataset(root)
    assert list(ds.procedures) == names
    assert all(len(p.frames) == 2 and p.load_frame(1).labels is not None for p in ds.procedures.values())
    assert not list(root.rglob(".complete"))


def test_unclosed_worker_procedure_fails_the_dataset(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(TipsegError, match="was not completed"):
        with DatasetWriter(root, name="x", instruments=INSTR) as dw:
            pw = ProcedureWriter(dw.procedure_folder("p"), camera_left=CAM)
            _arm_rows(pw, 0.0)  # never closed
    assert not root.exists() and not _leftovers(tmp_path, "ds")


@pytest.mark.parametrize("call,needle", [
    (lambda pw: pw.add_kinematics(0.0, "psm1", "scalpel", "tip", Pose()), "'scalpel' is not in dataset.yaml"),
    (lambda pw: pw.add_kinematics(float("nan"), "psm1", "lnd", "tip", Pose()), "timestamp_s is nan"),
    (lambda pw: pw.add_kinematics(0.0, "psm1", "lnd", "base", Pose(), jaw=0.1), "only tip rows carry"),
    (lambda pw: pw.add_frame(0, 0.0, np.zeros((60, 81, 3), np.uint8)), "left_rgb must be (60, 80, 3) uint8"),
    (lambda pw: pw.add_frame(0, 0.0, np.zeros((60, 80, 3), np.uint8), labels=np.full((60, 80), 4)), "labels must be"),
    (lambda pw: pw.add_frame("../x", 0.0, np.zeros((60, 80, 3), np.uint8)), "frame '../x' must start"),
    (lambda pw: [pw.add_frame(1, 0.0, np.zeros((60, 80, 3), np.uint8)) for _ in range(2)], "added twice"),
])
def test_writer_rejects_bad_input(tmp_path, call, needle):
    with pytest.raises(DataFormatError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        with DatasetWriter(tmp_path / "ds", name="x", instruments=INSTR) as dw:
            call(dw.procedure("p", camera_left=CAM))
    assert not (tmp_path / "ds").exists()


@pytest.fixture()
def example(tmp_path):
    return write_example_dataset(tmp_path / "ex", procedures=("porcine_distal_gastrectomy",), n_frames=3)


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, (old, text[:300])
    path.write_text(text.replace(old, new, 1))


P = "porcine_distal_gastrectomy"


@pytest.mark.parametrize("file,old,new,needle", [
    (f"{P}/frames.csv", "frame,timestamp_s,left", "frame,time,left", "frames.csv:1: missing column(s) timestamp_s"),
    (f"{P}/frames.csv", "left/000001.png", "../../../etc/passwd", "frames.csv:3: left path '../../../etc/passwd' escapes"),
    (f"{P}/frames.csv", "000002,", "000001,", "frames.csv:4: frame '000001' is listed twice (first on line 3)"),
    (f"{P}/frames.csv", "000001,0.53", "000001,nan", "frames.csv:3: timestamp_s is 'nan'"),
    (f"{P}/camera.yaml", "fx: ", "fq: ", "camera.yaml: left: missing fx"),
    (f"{P}/camera.yaml", "- [1.0, 0.0, 0.0, 0.005]", "- [2.0, 0.0, 0.0, 0.005]", "T_left_right is not a rigid"),
    ("dataset.yaml", "- porcine_distal_gastrectomy", "- porcine_distal_gastrectomy\n- cadaver_tme",
     "dataset.yaml: procedures: folder 'cadaver_tme' does not exist"),
    ("dataset.yaml", "parts: [base, wrist, tip]", "parts: [shaft, wrist, tip]", "parts must be [base, wrist, tip]"),
    ("dataset.yaml", "builtin:large_needle_driver", "cad/lnd", "is neither 'builtin:<model>' nor 'instruments/<type>'"),
])
def test_reader_errors_name_file_and_field(example, file, old, new, needle):
    _edit(example / file, old, new)
    with pytest.raises(DataFormatError) as e:
        read_dataset(example)
    assert needle in str(e.value), str(e.value)
    assert str(e.value).startswith(str(example / file.split("/")[0] if "/" in file else example / file))


def test_frame_without_kinematics_in_tolerance_names_the_frame(example):
    _edit(example / P / "frames.csv", "000002,1.03", "000002,5.03")
    proc = read_dataset(example).procedures[P]
    proc.load_frame(1)
    with pytest.raises(DataFormatError) as e:
        proc.load_frame("000002")
    msg = str(e.value)
    assert msg.startswith(f"{example / P / 'frames.csv'}:4 (frame 000002): no camera kinematics within 0.15 s of t=5.03")
    assert proc.load_frame(2, tolerance_s=10.0).kinematics.arms["psm1"].timestamp_s == pytest.approx(1.2)


def test_image_of_wrong_size_on_load(example):
    shutil.copy(example / P / "left" / "000000.png", example / P / "left" / "000001.png")
    import cv2

    cv2.imwrite(str(example / P / "left" / "000001.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(DataFormatError, match="image is 10x10, camera.yaml says 160x120") as e:
        read_dataset(example).procedures[P].load_frame(1)
    assert "000001.png" in str(e.value)
