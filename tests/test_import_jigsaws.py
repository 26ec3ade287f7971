"""`tipseg import jigsaws` (Cartesian tool-tip logs) and the checks both robot-log importers run (issue 17).

A small JIGSAWS-layout log (76 numbers per row, the slave-left block) is written from known joints and a
known remote centre of motion (RCM), 12 rows at 10 Hz, and imported through the CLI.
"""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
import yaml

from tipseg.data import read_dataset, validate_dataset
from tipseg.geometry import Pose, default_endoscope_camera, look_at
from tipseg.instruments import PSMJoints, forward_kinematics

KEYS = ("x", "y", "z", "qx", "qy", "qz", "qw")
# the RCM 30 cm in front of the camera, the shaft pointing back towards it: an RCM at the origin (the
# camera) needs the wrist folded back by about 165 degrees to reach the same tool-tip poses
RCM = look_at(eye=(0.0, 0.01, 0.30), target=(0.0, 0.0, 0.1), up=(0.0, -1.0, 0.0))
RCM = Pose(RCM.position, RCM.quaternion)


def joints(k):
    return [0.05 * np.sin(k), 0.04 * np.cos(k), 0.11 + 0.002 * k, 0.3 * np.sin(0.5 * k), 0.2, -0.1]


def pose_dict(p: Pose) -> dict:
    return dict(zip(KEYS, map(float, [*p.position, *p.quaternion])))


def jigsaws_rows(rcm: Pose, n: int = 12, gripper=lambda k: 0.4 + 0.1 * np.sin(k)) -> list[str]:
    rows = []
    for k in range(n):
        tip = forward_kinematics(PSMJoints(*joints(k)), rcm)["tip"]
        R = tip.rotation.as_matrix()
        block = [*(tip.position + 0.0102 * R[:, 2]), *R.reshape(-1), 0, 0, 0, 0, 0, 0, gripper(k)]
        rows.append(" ".join(f"{v:.9f}" for v in [0.0] * 38 + block + [0.0] * 19))
    return rows


def write_session(tmp_path, rows, rcm: Pose = RCM, camera_pose: Pose | None = None, **arm) -> None:
    cam = default_endoscope_camera(320, 240)
    doc = {"left": cam.to_dict()} | ({"pose": pose_dict(camera_pose)} if camera_pose is not None else {})
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump(doc))
    (tmp_path / "left").mkdir(exist_ok=True)
    for k in range(3):
        cv2.imwrite(str(tmp_path / "left" / f"f{k:03d}.png"), np.full((240, 320, 3), 90 + 10 * k, np.uint8))
    (tmp_path / "kt.txt").write_text("\n".join(rows) + "\n")
    session = {"procedure": "kt", "images": "left", "fps": 5.0, "camera": "camera.yaml",
               "arms": {"psm1": {"instrument": "large_needle_driver", "cartesian": "kt.txt", "block": "slave_left",
                                 "rate_hz": 10.0, "rcm": pose_dict(rcm)} | arm}}
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(session))


def errors(err: str) -> list[str]:
    return [x for x in err.splitlines() if x.startswith("error:")]


def test_a_log_with_the_right_rcm_imports_cleanly_as_jigsaws(tmp_path, tipseg_main):
    write_session(tmp_path, jigsaws_rows(RCM))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert "warning" not in err and "outside" not in err, err
    assert validate_dataset(tmp_path / "ds").ok
    ds = read_dataset(tmp_path / "ds")
    assert ds.meta["imported_from"] == "jigsaws"  # it said dvrk
    got = ds.procedures["kt"].load_frame(1).kinematics.arms["psm1"]  # t = 0.2 s: row 2
    want = forward_kinematics(PSMJoints(*joints(2)), RCM)
    np.testing.assert_allclose(got.parts["tip"].position, want["tip"].position, atol=2e-6)


def test_a_wrong_rcm_is_caught_by_the_joint_limits(tmp_path, tipseg_main):
    """The inverse kinematics reaches 0.0 mm residual from an RCM at the origin too, with the wrist pitch
    folded back by about 165 degrees (the LND's wrist limits are 80): refused, with the count per joint."""
    write_session(tmp_path, jigsaws_rows(RCM), rcm=Pose.identity())
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    lines = errors(err)
    assert code == 2 and len(lines) == 1, err
    assert "12 of 12 rows put joints outside the dVRK large needle driver's limits" in lines[0]
    assert re.search(r"wrist_(pitch|yaw) 12 \(limits -80\.\.80 deg\)", lines[0]), lines[0]
    assert "wrong RCM or hand-eye calibration" in lines[0] and "kt.txt" in lines[0]
    assert not (tmp_path / "ds").exists()
    doc = yaml.safe_load((tmp_path / "session.yaml").read_text())
    doc["arms"]["psm1"]["joint_limits"] = "warn"  # imported anyway, said loudly
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert "warning: arm psm1: 12 of 12 rows put joints outside" in err and "MOST ROWS" in err


def test_an_import_that_validate_rejects_exits_2_and_writes_nothing(tmp_path, tipseg_main):
    """JIGSAWS's gripper angle is not the jaw opening: -0.93 rad is beyond the LND's closing limit, so
    validate rejects the jaw rows. The import said 'wrote' and exited 0; now it names the problems."""
    write_session(tmp_path, jigsaws_rows(RCM, gripper=lambda k: -0.93))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    lines = errors(err)
    assert code == 2 and len(lines) == 1, err
    assert "does not validate" in lines[0] and "jaw" in lines[0] and "outside" in lines[0], lines[0]
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds.*"))
    doc = yaml.safe_load((tmp_path / "session.yaml").read_text())
    doc["arms"]["psm1"]["gripper_as_jaw"] = False  # the documented way out: no jaw column
    (tmp_path / "session.yaml").write_text(yaml.safe_dump(doc))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert validate_dataset(tmp_path / "ds").ok


def test_a_robot_frame_log_with_the_camera_pose_in_camera_yaml(tmp_path, tipseg_main):
    """camera.yaml's pose: (the camera in the robot frame) was dropped and kinematics_frame: camera forced.
    Now the RCM and the log stay in the robot frame and the camera's pose comes along as camera rows."""
    camera_in_robot = Pose([0.2, -0.1, 0.05], [0.1, 0.2, 0.3, 0.927])
    rcm_robot = camera_in_robot @ RCM  # the same scene as the camera-frame test, seen from the robot
    write_session(tmp_path, jigsaws_rows(rcm_robot), rcm=rcm_robot, camera_pose=camera_in_robot)
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    assert code == 0, err
    assert validate_dataset(tmp_path / "ds").ok
    kin = read_dataset(tmp_path / "ds").procedures["kt"].load_frame(1).kinematics
    np.testing.assert_allclose(kin.camera.matrix, camera_in_robot.matrix, atol=1e-9)
    tip_in_camera = kin.camera.inverse() @ kin.arms["psm1"].parts["tip"]
    want = forward_kinematics(PSMJoints(*joints(2)), RCM)["tip"]
    np.testing.assert_allclose(tip_in_camera.position, want.position, atol=2e-6)
    cam = yaml.safe_load((tmp_path / "camera.yaml").read_text())
    cam["kinematics_frame"] = "world"
    del cam["pose"]  # a robot-frame log without the camera's pose cannot be imported: said so
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump(cam))
    code, _, err = tipseg_main("import", "jigsaws", tmp_path / "session.yaml", "--out", tmp_path / "ds2")
    assert code == 2 and "needs the camera's pose" in err, err


def test_the_inverse_kinematics_shows_progress(capsys):
    from tipseg.data.importers.cartesian import joints_from_tool_tip

    rows = np.array([[float(v) for v in r.split()] for r in jigsaws_rows(RCM, n=3)])[:, 38:57]
    joints_from_tool_tip(rows[:, :3], rows[:, 3:12].reshape(-1, 3, 3), RCM, progress=True,
                         description="inverse kinematics psm1")
    seen = capsys.readouterr()
    assert "inverse kinematics psm1" in seen.out + seen.err and "3/3" in seen.out + seen.err


@pytest.mark.parametrize("tag", ["!!python/object/apply:os.system ['touch PWNED']",
                                 "!!python/name:os.system", "[unclosed"])
def test_a_session_yaml_with_a_python_tag_is_one_line_and_runs_nothing(tmp_path, tipseg_main, tag, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "session.yaml").write_text(f"procedure: {tag}\n")
    code, _, err = tipseg_main("import", "dvrk", tmp_path / "session.yaml", "--out", tmp_path / "ds")
    lines = errors(err)
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "session.yaml" in lines[0] and "not valid YAML" in lines[0]
    assert not (tmp_path / "PWNED").exists()
