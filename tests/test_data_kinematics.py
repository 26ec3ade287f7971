"""kinematics.csv: write/read, nearest-timestamp matching, and every kind of bad row."""

from __future__ import annotations

import numpy as np
import pytest

from tipseg.data import KinematicsRow, ProblemLog, read_kinematics, write_kinematics
from tipseg.errors import DataFormatError, QuaternionError
from tipseg.geometry import Pose

HEADER = "timestamp_s,arm,instrument_type,part,x,y,z,qx,qy,qz,qw"
TYPES = ("lnd",)


def rows_at(t, arm="psm1", q="0,0,0,1", jaw=None, with_camera=True):
    out = [f"{t},camera,endoscope,camera,0,0,0,0,0,0,1"] if with_camera else []
    for part in ("base", "wrist", "tip"):
        line = f"{t},{arm},lnd,{part},{t},0.01,0.1,{q}"
        if jaw is not False:
            line += "," + (str(jaw) if part == "tip" and jaw is not None else "")
        out.append(line)
    return out


def write(tmp_path, lines, header=HEADER + ",jaw"):
    p = tmp_path / "kinematics.csv"
    p.write_text("\n".join([header, *lines]) + "\n")
    return p


def test_write_read_round_trip_sorted_and_jaw(tmp_path):
    rows = []
    for t in (0.4, 0.0, 0.2):  # written out of order: the writer sorts
        rows.append(KinematicsRow(t, "camera", "endoscope", "camera", Pose((0, 0, -0.01))))
        for part in ("base", "wrist", "tip"):
            rows.append(KinematicsRow(t, "psm2", "lnd", part, Pose((t, 0.0, 0.1), (0, 0, np.sin(t / 2), np.cos(t / 2))),
                                      jaw=0.3 + t if part == "tip" else None))
    p = tmp_path / "k.csv"
    assert write_kinematics(p, rows) == 12
    text = p.read_text().splitlines()
    assert text[0] == HEADER + ",jaw" and [float(r.split(",")[0]) for r in text[1:]] == sorted(
        float(r.split(",")[0]) for r in text[1:])
    table = read_kinematics(p, TYPES)
    assert table.arm_names == ("psm2",) and table.instrument_types == {"lnd"}
    fk = table.match(0.21, 0.15)
    arm = fk.arms["psm2"]
    assert arm.timestamp_s == 0.2 and arm.jaw == pytest.approx(0.5) and arm.instrument_type == "lnd"
    np.testing.assert_allclose(arm.parts["tip"].matrix, rows[11].pose.matrix, atol=1e-12)
    np.testing.assert_allclose(fk.camera.position, [0, 0, -0.01])
    np.testing.assert_allclose(fk.in_camera("psm2", "base").position, [0.2, 0, 0.11])


def test_jaw_column_is_optional(tmp_path):
    p = write(tmp_path, rows_at(0.0, jaw=False), header=HEADER)
    assert read_kinematics(p).match(0.0).arms["psm1"].jaw is None


def test_nearest_match_and_tolerance_error_names_the_frame(tmp_path):
    p = write(tmp_path, [r for t in (0.0, 0.2, 0.4, 1.0) for r in rows_at(t)])
    table = read_kinematics(p)
    assert table.match(0.29).arms["psm1"].timestamp_s == 0.2
    assert table.match(0.31).arms["psm1"].timestamp_s == 0.4
    assert table.match(-0.1).arms["psm1"].timestamp_s == 0.0
    assert table.match(1.14).arms["psm1"].timestamp_s == 1.0
    with pytest.raises(DataFormatError) as e:
        table.match(0.7, 0.15, where="frames.csv:9 (frame 000007)")
    assert str(e.value).startswith("frames.csv:9 (frame 000007): no camera kinematics within 0.15 s of t=0.7")
    assert table.match(0.7, 0.31).arms["psm1"].timestamp_s in (0.4, 1.0)


def test_arm_missing_near_a_frame_is_an_error(tmp_path):
    lines = [r for t in (0.0, 0.2, 0.4) for r in rows_at(t)] + rows_at(0.4, arm="psm2", with_camera=False)
    table = read_kinematics(write(tmp_path, lines))
    assert table.arm_names == ("psm1", "psm2")
    table.match(0.4)
    with pytest.raises(DataFormatError, match="no arm psm2 kinematics within 0.15 s of t=0.1"):
        table.match(0.1)


def test_near_unit_quaternion_is_normalised(tmp_path):
    q = np.array([0.0, 0.0, 0.6, 0.8]) * 1.0009
    p = write(tmp_path, rows_at(0.0, q=",".join(map(str, q))))
    got = read_kinematics(p).match(0.0).arms["psm1"].parts["tip"].quaternion
    np.testing.assert_allclose(got, [0, 0, 0.6, 0.8], atol=1e-12)


# lines[i] is file line i + 2: [camera, base, wrist, tip] at t=0, then the same at t=0.2
@pytest.mark.parametrize("edit,line,needle", [
    (lambda L: L.__setitem__(3, L[3].replace("0,0,0,1", "0,0,0,1.01")), 5, "has norm 1.010000, not 1"),
    (lambda L: L.__setitem__(2, L[2].replace(",0.01,", ",nan,")), 4, "y is 'nan', not a finite number"),
    (lambda L: L.__setitem__(1, L[1].replace(",0.1,", ",inf,")), 3, "z is 'inf', not a finite number"),
    (lambda L: L.__setitem__(5, L[5].replace("0.2,", "0.1,", 1)), 7, "timestamps are not sorted: 0.1 s comes after 0.2"),
    (lambda L: L.__setitem__(1, L[1].replace("base", "shaft")), 3, "part 'shaft' is not one of"),
    (lambda L: L.__setitem__(1, L[1].replace(",lnd,", ",scalpel,")), 3, "instrument_type 'scalpel' is not in dataset"),
    (lambda L: L.__setitem__(1, L[1] + "0.5"), 3, "jaw is given on a base row"),
    (lambda L: L.__setitem__(0, L[0].replace("endoscope", "lnd")), 2, "camera rows need instrument_type=endoscope"),
    (lambda L: L.__setitem__(1, L[1].replace(",0,0,0,1,", ",0,0,0,1,1,")), 3, "13 fields, the header has 12"),
    (lambda L: L.pop(2), 3, "arm psm1 at t=0 s lacks the wrist row(s)"),
    (lambda L: L.insert(3, L[1]), 5, "arm psm1 has a second base row at t=0 s (first on line 3)"),
])
def test_bad_rows_name_file_and_line(tmp_path, edit, line, needle):
    lines = [r for t in (0.0, 0.2) for r in rows_at(t)]
    edit(lines)
    p = write(tmp_path, lines)
    with pytest.raises(DataFormatError) as e:
        read_kinematics(p, TYPES)
    assert str(e.value).startswith(f"{p}:{line}: "), str(e.value)
    assert needle in str(e.value)


def test_non_unit_quaternion_raises_quaternion_error_kind(tmp_path):
    lines = rows_at(0.0, q="0,0,0,2")
    with pytest.raises(QuaternionError, match="has norm 2.000000"):
        read_kinematics(write(tmp_path, lines))


@pytest.mark.parametrize("header,needle", [
    ("timestamp_s,arm,instrument_type,part,x,y,z,qx,qy,qz", "missing column(s) qw"),
    (HEADER + ",jaw,speed", "unknown column(s) speed"),
    ("", "missing column(s) timestamp_s"),
])
def test_bad_header(tmp_path, header, needle):
    p = write(tmp_path, rows_at(0.0), header=header)
    with pytest.raises(DataFormatError, match=needle.replace("(", r"\(").replace(")", r"\)")) as e:
        read_kinematics(p)
    assert str(e.value).startswith(f"{p}:1: ")


def test_no_camera_rows_and_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="no camera rows"):
        read_kinematics(write(tmp_path, rows_at(0.0, with_camera=False)))
    with pytest.raises(DataFormatError, match="cannot read kinematics"):
        read_kinematics(tmp_path / "nope.csv")


def test_collecting_log_lists_every_problem(tmp_path):
    lines = [r for t in (0.0, 0.2, 0.4) for r in rows_at(t)]
    lines[2] = lines[2].replace(",0.01,", ",nan,")  # line 4
    lines[7] = lines[7].replace("0,0,0,1", "0,0,3,1")  # line 9
    lines[9] = lines[9].replace("base", "bse")  # line 11
    log = ProblemLog(collect=True)
    table = read_kinematics(write(tmp_path, lines), TYPES, log)
    where = [p.where.rsplit(":", 1)[1] for p in log.problems]
    assert where[:3] == ["4", "9", "11"], log.problems
    assert table.camera is not None and len(table.camera.timestamps) == 3


def test_parsing_many_rows_is_fast(tmp_path):
    import time

    lines = [r for k in range(3000) for r in rows_at(round(k * 0.2, 3), jaw=0.2)]  # 12000 rows
    p = write(tmp_path, lines)
    t0 = time.perf_counter()
    table = read_kinematics(p)
    t1 = time.perf_counter()
    for k in range(1000):
        table.match(k * 0.6 + 0.01)
    t2 = time.perf_counter()
    assert t1 - t0 < 2.0 and (t2 - t1) / 1000 < 2e-3, (t1 - t0, t2 - t1)


def test_interpolated_matching_against_hand_computed_poses(tmp_path):
    rows = []
    for t, angle in ((0.0, 0.0), (0.2, np.pi / 2)):  # 5 Hz: 90 deg about z and 2 cm along x in 0.2 s
        rows.append(KinematicsRow(t, "camera", "endoscope", "camera", Pose((0, 0, 10 * t))))
        for part in ("base", "wrist", "tip"):
            q = (0, 0, np.sin(angle / 2), np.cos(angle / 2))
            rows.append(KinematicsRow(t, "psm1", "lnd", part, Pose((0.1 * t, 0.0, 0.1), q),
                                      jaw=0.2 + t if part == "tip" else None))
    p = tmp_path / "k.csv"
    write_kinematics(p, rows)
    table = read_kinematics(p, TYPES)
    fk = table.match(0.05, 0.15, mode="interpolate")  # a quarter of the way
    tip = fk.arms["psm1"].parts["tip"]
    np.testing.assert_allclose(tip.position, [0.005, 0.0, 0.1], atol=1e-12)
    a = np.pi / 2 / 4  # slerp: a quarter of the angle, about the same axis
    np.testing.assert_allclose(np.abs(tip.quaternion), [0, 0, np.sin(a / 2), np.cos(a / 2)], atol=1e-9)
    assert fk.arms["psm1"].jaw == pytest.approx(0.25)
    np.testing.assert_allclose(fk.camera.position, [0, 0, 0.5], atol=1e-12)
    near = table.match(0.05, 0.15)  # nearest (the paper): the t = 0 row set, unchanged
    np.testing.assert_allclose(near.arms["psm1"].parts["tip"].position, [0.0, 0.0, 0.1])
    with pytest.raises(DataFormatError, match="no camera kinematics within 0.15 s"):
        table.match(0.5, 0.15, mode="interpolate")  # after the log: nothing is extrapolated
    with pytest.raises(DataFormatError, match="within 0.04 s"):
        table.match(0.1, 0.04, mode="interpolate")  # 0.1 s from either sample: too stale for 0.04 s
    with pytest.raises(ValueError, match="mode"):
        table.match(0.1, mode="cubic")


@pytest.mark.parametrize("static", [{"kinematics_frame": "camera"},
                                    {"pose": {"x": 0.0, "y": 0.0, "z": 0.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, "qw": 1.0}}])
def test_a_static_camera_is_given_once_in_camera_yaml(static, tmp_path, tipseg_main):
    import yaml

    from tipseg.data import read_dataset, validate_dataset
    from tipseg.data.example import write_example_dataset

    root = tmp_path / "ex"
    write_example_dataset(root)  # its camera rows are all the identity
    before = read_dataset(root).procedures["cadaver_tme"].load_frame(1)
    folder = root / "cadaver_tme"
    csv_path = folder / "kinematics.csv"
    rows = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(r for r in rows if ",camera,endoscope,camera," not in r) + "\n")
    code, out, err = tipseg_main("validate", root)
    assert code == 2 and "no camera rows" in out + err and "camera.yaml (pose: or kinematics_frame: camera)" in out + err
    cam = yaml.safe_load((folder / "camera.yaml").read_text())
    (folder / "camera.yaml").write_text(yaml.safe_dump(cam | static))
    assert validate_dataset(root).ok, validate_dataset(root).problems
    after = read_dataset(root).procedures["cadaver_tme"].load_frame(1)
    np.testing.assert_allclose(after.kinematics.camera.matrix, before.kinematics.camera.matrix)
    for arm in before.kinematics.arms:
        np.testing.assert_allclose(after.kinematics.arms[arm].parts["tip"].matrix,
                                   before.kinematics.arms[arm].parts["tip"].matrix)
    csv_path.write_text("\n".join(rows) + "\n")  # camera rows back as well: ambiguous
    code, out, err = tipseg_main("validate", root)
    assert code == 2 and "keep one of the two" in out + err
