"""`tipseg import dvrk` on joint logs written in the layout of `rostopic echo -p` (issue 9)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from tipseg.data import read_dataset, validate_dataset
from tipseg.data.importers import read_joint_log
from tipseg.geometry import Pose, default_endoscope_camera, look_at
from tipseg.instruments import PSMJoints, forward_kinematics

T0 = 1_700_000_000.0  # an epoch clock, as ROS writes it
NAMES = ("outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "outer_wrist_pitch", "outer_wrist_yaw")


def _joints(k):
    return [0.05 * np.sin(k), 0.04 * np.cos(k), 0.11 + 0.002 * k, 0.3 * np.sin(0.5 * k), 0.2, -0.1]


def _rostopic_js(path, n, names, order):
    head = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id"]
    head += [f"field.name{i}" for i in range(len(names))] + [f"field.position{i}" for i in range(len(names))]
    lines = [",".join(head)]
    for k in range(n):
        t = int((T0 + 0.1 * k) * 1e9)
        vals = _joints(k) if len(names) == 6 else [0.4 + 0.1 * np.sin(k)]
        vals = [vals[i] for i in order]
        lines.append(",".join([str(t + 5), str(k), str(t), ""] + [names[i] for i in order] + [repr(float(v)) for v in vals]))
    path.write_text("\n".join(lines) + "\n")


def _session(tmp_path, n_frames=3):
    cam = default_endoscope_camera(320, 240)
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump({"left": cam.to_dict()}))
    (tmp_path / "left").mkdir()
    rows = ["file,timestamp_s"]
    for k in range(n_frames):
        cv2.imwrite(str(tmp_path / "left" / f"f{k:03d}.png"), np.full((240, 320, 3), 90 + 10 * k, np.uint8))
        rows.append(f"f{k:03d}.png,{T0 + 0.2 * k + 0.01}")
    (tmp_path / "left" / "timestamps.csv").write_text("\n".join(rows) + "\n")
    _rostopic_js(tmp_path / "PSM1_measured_js.csv", 12, NAMES, [3, 0, 1, 2, 5, 4])  # columns shuffled by name
    _rostopic_js(tmp_path / "PSM1_jaw_measured_js.csv", 12, ("jaw",), [0])
    # the RCM 14 cm in front of the camera, the shaft pointing back towards the camera's view centre
    rcm = look_at(eye=(0.03, -0.02, 0.01), target=(0.0, 0.0, 0.14), up=(0.0, -1.0, 0.0))
    rcm = Pose(rcm.position, rcm.quaternion)
    q = rcm.quaternion
    session = {"procedure": "knot_tying_1", "images": "left", "timestamps": "left/timestamps.csv",
               "camera": "camera.yaml",
               "arms": {"psm1": {"instrument": "large_needle_driver", "joints": "PSM1_measured_js.csv",
                                 "jaw": "PSM1_jaw_measured_js.csv",
                                 "rcm": dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"),
                                                 map(float, [*rcm.position, *q])))}}}
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(session))
    return rcm


def test_dvrk_joint_logs_become_a_valid_dataset_posed_by_forward_kinematics(tmp_path, tipseg_main):
    rcm = _session(tmp_path)
    code, out, err = tipseg_main("import", "dvrk", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert "3 frames" in out and "12 joint samples" in out
    report = validate_dataset(tmp_path / "ds")
    assert report.ok, report.problems  # the chain, units and view checks included
    proc = read_dataset(tmp_path / "ds").procedures["knot_tying_1"]
    assert [round(r.timestamp_s, 3) for r in proc.frames] == [0.01, 0.21, 0.41]  # the epoch clock shifted
    frame = proc.load_frame(1)  # t = 0.21 s: the joint sample k = 2 (t = 0.2 s)
    want = forward_kinematics(PSMJoints(*_joints(2), jaw=0.4 + 0.1 * np.sin(2)), rcm)
    got = frame.kinematics.arms["psm1"]
    np.testing.assert_allclose(got.parts["tip"].matrix, want["tip"].matrix, atol=1e-9)
    assert got.jaw == pytest.approx(0.4 + 0.1 * np.sin(2))
    np.testing.assert_allclose(frame.kinematics.camera.matrix, np.eye(4))  # kinematics_frame: camera
    # hand-computed at zero joints: the tip lies (insertion - 15.6 mm + 9.1 mm) along the RCM's z
    zero = forward_kinematics(PSMJoints(insertion=0.12), rcm)["tip"].position
    np.testing.assert_allclose(zero, rcm.position + (0.12 - 0.0156 + 0.0091) * rcm.rotation.apply([0, 0, 1]), atol=1e-9)
    code, out, err = tipseg_main("render", tmp_path / "ds", "--out", tmp_path / "r")
    assert code == 0, err  # instrument pixels in view


def test_plain_joint_logs_and_units_mistakes(tmp_path):
    path = tmp_path / "plain.csv"
    path.write_text("timestamp_s,yaw,pitch,insertion,roll,wrist_pitch,wrist_yaw,jaw\n0.0,0,0,0.12,0,0,0,0.3\n"
                    "0.1,0.01,0,0.121,0,0,0,0.35\n")
    log = read_joint_log(path)
    assert log.joints.shape == (2, 6) and log.jaw.tolist() == [0.3, 0.35]
    path.write_text("timestamp_s,yaw,pitch,insertion,roll,wrist_pitch,wrist_yaw\n0.0,0,0,120,0,0,0\n")
    with pytest.raises(Exception, match="millimetres"):
        read_joint_log(path)
    path.write_text("timestamp_s,yaw,pitch,insertion,roll,wrist_pitch,wrist_yaw\n0.0,30,0,0.12,0,0,0\n")
    with pytest.raises(Exception, match="degrees"):
        read_joint_log(path)
    path.write_text("time,a,b\n0,1,2\n")
    with pytest.raises(Exception, match="accepted: rostopic echo -p"):
        read_joint_log(path)


def test_dvrk_bad_session_is_one_line(tmp_path, tipseg_main):
    _session(tmp_path)
    doc = yaml.safe_load((tmp_path / "session.yaml").read_text())
    del doc["camera"]
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = tipseg_main("import", "dvrk", tmp_path / "bad.yaml", "--out", tmp_path / "ds")
    lines = [x for x in err.strip().splitlines() if x.startswith("error:")]
    assert code == 2 and len(lines) == 1 and "missing field(s) camera" in lines[0], err


def test_jigsaws_tool_tip_log_is_inverted_to_the_chain(tmp_path, tipseg_main):
    """A JIGSAWS-layout log (76 numbers per row, slave left = columns 39-57) of known joints comes back as
    those joints, with the 10.2 mm tool-tip-to-hinge offset handled."""
    rcm = _session(tmp_path)
    rows = []
    for k in range(12):
        tip = forward_kinematics(PSMJoints(*_joints(k)), rcm)["tip"]
        R = tip.rotation.as_matrix()
        p = tip.position + 0.0102 * R[:, 2]  # the tool tip, beyond the hinge along the jaws
        block = [*p, *R.reshape(-1), 0, 0, 0, 0, 0, 0, 0.4 + 0.1 * np.sin(k)]
        rows.append(" ".join(f"{v:.9f}" for v in [0.0] * 38 + block + [0.0] * 19))
    (tmp_path / "kt.txt").write_text("\n".join(rows) + "\n")
    doc = yaml.safe_load((tmp_path / "session.yaml").read_text())
    arm = doc["arms"]["psm1"]
    for key in ("joints", "jaw"):
        del arm[key]
    arm |= {"cartesian": "kt.txt", "block": "slave_left", "rate_hz": 10.0, "start": T0}
    (tmp_path / "jig.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "jig.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert "inverse kinematics residual at most" in err
    assert validate_dataset(tmp_path / "ds").ok
    got = read_dataset(tmp_path / "ds").procedures["knot_tying_1"].load_frame(1).kinematics.arms["psm1"]
    want = forward_kinematics(PSMJoints(*_joints(2)), rcm)
    for part in ("base", "wrist", "tip"):
        np.testing.assert_allclose(got.parts[part].position, want[part].position, atol=2e-6)
    assert got.jaw == pytest.approx(0.4 + 0.1 * np.sin(2), abs=1e-6)
    (tmp_path / "kt.txt").write_text(rows[0][: len(rows[0]) // 2] + "\n")
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "jig.yaml", "--out", tmp_path / "ds2")
    assert code == 2 and "a JIGSAWS kinematics row has 76" in err and "kt.txt:1" in err
