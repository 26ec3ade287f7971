"""docs/images/real_cad.py converts both AMBF description layouts (issue 17: the newer psm1.yaml raised
``KeyError: 'JOINT tool pitch link-tool gripper1 link'``).

A synthetic AMBF description is written from the built-in large needle driver: each body placed at its
part frame (times a body-frame turn) in an arbitrary world, its mesh in the body frame, the joint axes in
the parent bodies' frames. Converting it must give back the built-in model's geometry.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import yaml
from scipy.spatial.transform import Rotation

from tipseg.instruments import PSMJoints, builtin_model, forward_kinematics, load_cad_instrument

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "images" / "real_cad.py"


def _script():
    spec = importlib.util.spec_from_file_location("real_cad_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _write_adf(root: Path, layout: str, scale: float = 1.0) -> str:
    """An AMBF description of the built-in LND in ``layout`` ('old' = blender-psm.yaml, 'new' = psm1.yaml)."""
    model = builtin_model("large_needle_driver")
    ours = forward_kinematics(PSMJoints(insertion=0.12))
    W = _T(Rotation.from_euler("xyz", [0.6, -0.5, 2.1]).as_matrix(), [1.0, 1.3, 1.35])
    s = " simple" if layout == "new" else ""  # the newer psm1.yaml of LND_400006_SIMPLE names them so
    names = {"roll": f"tool roll link{s}", "pitch": f"tool pitch link{s}", "yaw": f"tool yaw link{s}",
             "g1": "tool gripper1" + (s or " link"), "g2": "tool gripper2" + (s or " link")}
    part_of = {"roll": "base", "pitch": "wrist", "yaw": "tip", "g1": "tip", "g2": "tip"}
    turn = {k: Rotation.from_euler("xyz", [0.3 * i, -0.2 * i, 0.5]).as_matrix() for i, k in enumerate(names)}
    # AMBF's body origins: the roll link's at the roll joint, 200 mm back along the shaft; the pitch link's on
    # the pitch axis; the grippers' (and the yaw link's) at the hinge
    body = {k: _T(turn[k], [0.0, 0.0, -0.2] if k == "roll" else np.zeros(3)) for k in names}
    pose = {k: W @ ours[part_of[k]].matrix @ body[k] for k in names}
    pieces = {"roll": [pc for pc in model.pieces if pc.part == "base"],
              "pitch": [pc for pc in model.pieces if pc.part == "wrist"],
              "yaw": [pc for pc in model.pieces if pc.part == "tip" and not pc.hinge],
              "g2": [pc for pc in model.pieces if pc.hinge == +1],  # opens towards the tip frame's +y: upper
              "g1": [pc for pc in model.pieces if pc.hinge == -1]}
    if layout == "old":  # no tool yaw link: the hinge hub goes with a jaw
        pieces["g2"] = pieces["g2"] + pieces.pop("yaw")
        del names["yaw"]
    (root / "adf" / "high_res").mkdir(parents=True)
    doc = {"bodies": [f"BODY {n}" for n in names.values()], "joints": [], "high resolution path": "./high_res/"}
    for k, name in names.items():
        mesh = o3d.geometry.TriangleMesh()
        for pc in pieces[k]:
            mesh += pc.mesh
        mesh.transform(np.linalg.inv(body[k]))  # the mesh in its body frame
        mesh.scale(scale, center=np.zeros(3))
        o3d.io.write_triangle_mesh(str(root / "adf" / "high_res" / f"{name}.STL"), mesh.compute_triangle_normals())
        r, p, y = Rotation.from_matrix(pose[k][:3, :3]).as_euler("xyz")
        x_, y_, z_ = (scale * pose[k][:3, 3]).tolist()
        doc[f"BODY {name}"] = {"name": name, "mesh": f"{name}.STL", "location": {
            "position": {"x": x_, "y": y_, "z": z_}, "orientation": {"r": float(r), "p": float(p), "y": float(y)}}}
    hinge_parent = "yaw" if layout == "new" else "pitch"
    joints = [("roll", "pitch", W[:3, :3] @ ours["wrist"].rotation.apply([0, 0, 1]))]
    if layout == "new":
        joints.append(("pitch", "yaw", W[:3, :3] @ ours["tip"].rotation.apply([1, 0, 0])))
    x_tip = W[:3, :3] @ ours["tip"].rotation.apply([1, 0, 0])
    joints += [(hinge_parent, "g1", x_tip), (hinge_parent, "g2", -x_tip)]
    for parent, child, axis in joints:
        a = np.linalg.inv(pose[parent][:3, :3]) @ axis  # in the parent body's frame
        # the newer layout's joint names do not match its bodies' (tool yaw link-tool gripper1 link)
        key = f"JOINT {names[parent].replace(' link simple', ' link').replace(' simple', ' link')}-" \
              f"{names[child].replace(' simple', ' link')}"
        doc["joints"].append(key)
        doc[key] = {"parent": f"BODY {names[parent]}", "child": f"BODY {names[child]}",
                    "parent axis": dict(zip("xyz", map(float, a)))}
    (root / "adf" / "psm.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return "adf/psm.yaml"


@pytest.mark.parametrize(("layout", "scale"), [("old", 1.0), ("new", 1.0), ("new", 10.0)])
def test_both_ambf_layouts_convert_back_to_the_instrument(tmp_path, layout, scale):
    real_cad = _script()
    adf = _write_adf(tmp_path / "ambf", layout, scale)
    folder = real_cad.convert(tmp_path / "ambf", tmp_path / "ds" / "instruments" / "ambf_psm_tool", adf)
    model = load_cad_instrument(folder)  # the joint check included
    ref = builtin_model("large_needle_driver")
    for part in ("base", "wrist", "tip"):
        a, b = np.asarray(model.part_mesh(part, 0.5).vertices), np.asarray(ref.part_mesh(part, 0.5).vertices)
        np.testing.assert_allclose([a.min(axis=0), a.max(axis=0)], [b.min(axis=0), b.max(axis=0)], atol=2e-5)
    spec = yaml.safe_load((folder / "instrument.yaml").read_text())
    assert ("hub" in spec["parts"]["tip"]) == (layout == "new")


def test_a_missing_body_or_joint_is_one_line(tmp_path):
    real_cad = _script()
    adf = _write_adf(tmp_path / "ambf", "new")
    doc = yaml.safe_load((tmp_path / "ambf" / adf).read_text())
    for key in [k for k in doc if k.startswith("JOINT") and "gripper1" in k]:
        del doc[key]
    (tmp_path / "ambf" / adf).write_text(yaml.safe_dump(doc))
    with pytest.raises(SystemExit, match=r"no JOINT whose child is BODY tool gripper1 simple \(joints: "):
        real_cad.convert(tmp_path / "ambf", tmp_path / "out", adf)
    del doc["BODY tool roll link simple"]
    (tmp_path / "ambf" / adf).write_text(yaml.safe_dump(doc))
    with pytest.raises(SystemExit, match=r"no body named like 'tool roll link' \(bodies: "):
        real_cad.convert(tmp_path / "ambf", tmp_path / "out", adf)
