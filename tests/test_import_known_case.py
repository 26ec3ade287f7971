"""Imported kinematics render masks that line up with the labels, on a case whose truth is known (issue 9).

The known case is a synthetic frame generated with no kinematics error: its labels were drawn from the
generator's true joint values. Those joints (and the RCMs, in the camera frame of that frame) are written
as a dVRK joint log and as a JIGSAWS tool-tip log, imported, rendered, and compared with the labels.
"""

from __future__ import annotations

import csv

import cv2
import pytest
import yaml

from tipseg.config import SYNTH_PRESETS, RenderConfig, SynthConfig, load_config
from tipseg.data import labelme_to_label_map, read_dataset
from tipseg.instruments import forward_kinematics, load_instrument
from tipseg.render import KinematicsRenderer
from tipseg.synth.generator import ProcedureJob, ProcedureWorld, generate
from tipseg.synth.profiles import load_profiles


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    root = tmp_path_factory.mktemp("known")
    d = SYNTH_PRESETS["tiny"].model_dump() | {"workers": 1, "procedures": ("cadaver_tme",), "frames_per_procedure": 1}
    d["deviation"] = {**d["deviation"], "scale": 0.0}
    cfg = load_config(SynthConfig, d)
    generate(root / "synth", cfg, progress=False)
    proc = read_dataset(root / "synth").procedures["cadaver_tme"]
    rec = proc.frames[0]
    world = ProcedureWorld(ProcedureJob(0, load_profiles(["cadaver_tme"])[0], cfg))
    t = rec.timestamp_s
    camera_inv = world.plan.camera_pose(t).inverse()
    arms = {a.name: (a.instrument_type, world.plan.joints(i, t), camera_inv @ a.rcm) for i, a in enumerate(world.plan.arms)}
    labels = labelme_to_label_map(rec.label, proc.camera_left.height, proc.camera_left.width)[0]
    # every arm is imported: the import validates what it writes, and validate's view check looks at the wrist
    # and tip geometry, so psm1 (its hinge at u = 320.5, just right of the 320 px image, 1505 tip pixels in
    # it) and psm3 (only its wrist in view) pass; an earlier check of the hinge alone refused them
    assert len(arms) == 3 and (labels == 3).sum() > 100
    session = root / "session"
    (session / "left").mkdir(parents=True)
    image = cv2.imread(str(rec.left))
    cv2.imwrite(str(session / "left" / "f000.png"), image)
    (session / "left" / "timestamps.csv").write_text(f"file,timestamp_s\nf000.png,{t!r}\n")
    (session / "camera.yaml").write_text(yaml.safe_dump({"left": proc.camera_left.to_dict()}))
    for name, (_, q, _) in arms.items():  # plain dVRK joint logs
        with open(session / f"{name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["timestamp_s", "yaw", "pitch", "insertion", "roll", "wrist_pitch", "wrist_yaw", "jaw"])
            for dt in (-0.01, 0.0, 0.01):
                w.writerow([repr(t + dt), q.yaw, q.pitch, q.insertion, q.roll, q.wrist_pitch, q.wrist_yaw, q.jaw])
    return root, session, arms, labels, t


def _rcm(pose) -> dict:
    return dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), map(float, [*pose.position, *pose.quaternion])))


def _session_yaml(session, arms, per_arm) -> None:
    doc = {"procedure": "known", "images": "left", "timestamps": "left/timestamps.csv", "camera": "camera.yaml",
           "arms": {name: {"instrument": kind, "rcm": _rcm(rcm), **per_arm(name)} for name, (kind, _, rcm) in arms.items()}}
    (session / "session.yaml").write_text(yaml.safe_dump(doc))


def _render_against_labels(ds_root, labels) -> dict[int, float]:
    ds = read_dataset(ds_root)
    proc = ds.procedures["known"]
    instruments = {t: load_instrument(spec, ds.root) for t, spec in ds.instruments.items()}
    res = KinematicsRenderer(RenderConfig(decimation=1, scale=1)).render_frame(proc.camera_left,
                                                                             proc.load_frame(0).kinematics, instruments)
    out = {}
    for k in (1, 2, 3):
        a, b = res.labels == k, labels == k
        if (a | b).any():  # a part out of view in both: nothing to compare
            out[k] = (a & b).sum() / (a | b).sum()
    fg_a, fg_b = res.labels > 0, labels > 0
    out[0] = (fg_a & fg_b).sum() / max((fg_a | fg_b).sum(), 1)
    return out


def test_a_dvrk_joint_log_of_the_true_joints_renders_onto_the_labels(known, tipseg_main):
    root, session, arms, labels, _ = known
    _session_yaml(session, arms, lambda name: {"joints": f"{name}.csv"})
    code, _, err = tipseg_main("import", "dvrk", session / "session.yaml", "--out", root / "dvrk")
    assert code == 0, err
    iou = _render_against_labels(root / "dvrk", labels)
    assert (labels == 3).sum() > 100
    # the labels are LabelMe polygons of the generator's render (measured: IoU 0.9998 for the tip)
    assert iou[0] > 0.97 and iou[3] > 0.97 and min(iou.values()) > 0.95, iou


def test_a_jigsaws_tool_tip_log_of_the_true_poses_renders_onto_the_labels(known, tipseg_main):
    root, session, arms, labels, t = known
    blocks = {}  # JIGSAWS logs two slave arms; a third arm keeps its joint log
    for k, (name, (_, q, rcm)) in enumerate(sorted(arms.items())[:2]):
        tip = forward_kinematics(q, rcm)["tip"]
        R = tip.rotation.as_matrix()
        blocks[name] = ("slave_left", "slave_right")[k], [*(tip.position + 0.0102 * R[:, 2]), *R.reshape(-1),
                                                         0, 0, 0, 0, 0, 0, q.jaw]
    row = [0.0] * 38 + [0.0] * 19 * 2
    for block, values in blocks.values():
        start = 38 if block == "slave_left" else 57
        row[start:start + 19] = values
    (session / "kt.txt").write_text(" ".join(f"{v:.9f}" for v in row) + "\n")
    _session_yaml(session, arms, lambda name: {"cartesian": "kt.txt", "block": blocks[name][0], "rate_hz": 30.0,
                                               "start": float(t)} if name in blocks else {"joints": f"{name}.csv"})
    code, _, err = tipseg_main("import", "jigsaws", session / "session.yaml", "--out", root / "jigsaws")
    assert code == 0, err
    assert "inverse kinematics residual at most" in err
    iou = _render_against_labels(root / "jigsaws", labels)
    assert iou[0] > 0.97 and iou[3] > 0.97 and min(iou.values()) > 0.95, iou
