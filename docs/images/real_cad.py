"""A real instrument CAD model (AMBF's dVRK PSM tool) as a tipseg instrument, rendered beside the built-in one.

    .venv/bin/python docs/images/real_cad.py AMBF_REPO [--out docs/images/real_cad.png]
        [--json docs/results/real_cad_vs_builtin.json] [--instrument-dir DIR]

AMBF_REPO is a checkout of https://github.com/WPI-AIM/ambf. Its ``blender-psm.yaml`` description places
each body of the PSM at zero joint values (``location``: position + fixed-axis roll/pitch/yaw); the tool's
bodies are the shaft with its proximal clevis (``tool roll link``), the distal clevis (``tool pitch
link``) and the two jaws (``tool gripper1/2 link``), meshes in metres. This script is the conversion a
user does once: it maps AMBF's zero pose onto tipseg's part frames at zero joints (shaft direction, pitch
axis, the pitch axis point and the yaw axis point), writes each mesh in its part frame into an
``instruments/<type>/`` folder (instrument.yaml + STL files), loads it back with
``tipseg.instruments.load_instrument`` (size check, decimation check), and renders it and the built-in
large needle driver with the same kinematics. It also measures how far the built-in model is from the real
one: the per-part IoU of the two renders over random poses.

The meshes are not committed (they are AMBF's); the picture and the figures are.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np
import open3d as o3d
import yaml
from scipy.spatial.transform import Rotation

from tipseg.config import RenderConfig
from tipseg.geometry import PinholeCamera, Pose, look_at
from tipseg.instruments import PSMJoints, builtin_model, forward_kinematics, load_instrument
from tipseg.render import ArmState, KinematicsRenderer, colour_labels

ADF = "ambf_models/descriptions/multi-bodies/robots/blender-psm.yaml"
MESHES = "ambf_models/meshes/blender_afmb/psm/high_res"
BODIES = {"tool roll link": "base", "tool pitch link": "wrist", "tool gripper1 link": "tip", "tool gripper2 link": "tip"}


def _body_pose(adf: dict, body: str) -> np.ndarray:
    loc = adf[f"BODY {body}"]["location"]
    o = loc["orientation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [o["r"], o["p"], o["y"]]).as_matrix()  # AMBF: fixed-axis r, p, y
    T[:3, 3] = [loc["position"][k] for k in "xyz"]
    return T


def _joint_axis(adf: dict, parent: str, child: str) -> np.ndarray:
    """The joint axis between two bodies, in AMBF's world at zero joints."""
    j = adf[f"JOINT {parent}-{child}"]
    a = np.array([j["parent axis"][k] for k in "xyz"], float)
    return _body_pose(adf, parent)[:3, :3] @ (a / np.linalg.norm(a))


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def convert(ambf: Path, out: Path) -> Path:
    """Write ``out/instrument.yaml`` and the four meshes in tipseg's part frames; returns ``out``."""
    adf = yaml.safe_load(subprocess.run(["git", "-C", str(ambf), "show", f"HEAD:{ADF}"], check=True,
                                        capture_output=True).stdout) if (ambf / "HEAD").exists() else \
        yaml.safe_load((ambf / ADF).read_text())
    ours = forward_kinematics(PSMJoints(insertion=0.12))  # tipseg's part frames at zero joints
    # AMBF's zero pose: the shaft runs from the roll link towards the jaws; the pitch axis is the roll ->
    # pitch joint's axis, through the pitch link's origin; the yaw (jaw hinge) axis goes through the jaws'.
    shaft = _body_pose(adf, "tool pitch link")[:3, 3] - _body_pose(adf, "tool roll link")[:3, 3]
    shaft /= np.linalg.norm(shaft)
    pitch_axis = _joint_axis(adf, "tool roll link", "tool pitch link")
    pitch_axis -= shaft * (pitch_axis @ shaft)
    pitch_axis /= np.linalg.norm(pitch_axis)
    # the rotation taking AMBF's (shaft, pitch axis) to ours (base z, wrist z), and the pitch points together
    A = np.stack([shaft, pitch_axis, np.cross(shaft, pitch_axis)], axis=1)
    b_z, w_z = ours["base"].rotation.apply([0, 0, 1]), ours["wrist"].rotation.apply([0, 0, 1])
    B = np.stack([b_z, w_z, np.cross(b_z, w_z)], axis=1)
    Q = B @ A.T
    to_ours = _rigid(Q, ours["base"].position - Q @ _body_pose(adf, "tool pitch link")[:3, 3])
    hinge_ambf = to_ours @ _body_pose(adf, "tool gripper1 link")
    offset_mm = 1000 * np.linalg.norm(hinge_ambf[:3, 3] - ours["tip"].position)
    # which gripper is tipseg's upper jaw (hinge +1 opens towards the tip frame's +y)
    tip_y = ours["tip"].rotation.apply([0, 1, 0])
    opening = {g: Q @ np.cross(_joint_axis(adf, "tool pitch link", g), shaft) for g in ("tool gripper1 link", "tool gripper2 link")}
    upper = max(opening, key=lambda g: opening[g] @ tip_y)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for body, part in BODIES.items():
        mesh = o3d.io.read_triangle_mesh(str(_mesh_path(ambf, body, out)))
        T = ours[part].inverse().matrix @ to_ours @ _body_pose(adf, body)
        mesh.transform(T)
        name = body.replace(" ", "_") + ".stl"
        mesh.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(out / name), mesh)
        files[body] = name
    lower = next(g for g in opening if g != upper)
    spec = {"name": "ambf_psm_tool", "units": "m",
            "parts": {"base": files["tool roll link"], "wrist": files["tool pitch link"],
                      "tip": {"upper": files[upper], "lower": files[lower]}},
            "materials": {"base": "shaft"}}
    (out / "instrument.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    print(f"AMBF's jaw hinge lies {offset_mm:.2f} mm from tipseg's tip frame origin; upper jaw = {upper}")
    return out


def _mesh_path(ambf: Path, body: str, scratch: Path) -> Path:
    rel = f"{MESHES}/{body}.STL"
    if (ambf / rel).is_file():
        return ambf / rel
    path = scratch / ("raw_" + body.replace(" ", "_") + ".STL")  # a bare git directory: read the blob
    path.write_bytes(subprocess.run(["git", "-C", str(ambf), "show", f"HEAD:{rel}"], check=True, capture_output=True).stdout)
    return path


def _scene(rng: np.random.Generator) -> tuple[PSMJoints, Pose]:
    q = PSMJoints(yaw=0.0, pitch=0.0, insertion=0.12, roll=rng.uniform(-np.pi, np.pi),
                  wrist_pitch=rng.uniform(-1.2, 1.2), wrist_yaw=rng.uniform(-1.2, 1.2), jaw=rng.uniform(0.0, 1.0))
    wrist = forward_kinematics(q)["wrist"].position
    side = rng.normal(size=3)
    side -= side[2] * np.array([0, 0, 1.0])
    eye = wrist + 0.06 * side / np.linalg.norm(side) + np.array([0, 0, -0.02])
    return q, look_at(eye, wrist + rng.normal(scale=0.002, size=3), up=(0.0, 0.0, 1.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("ambf", type=Path)
    p.add_argument("--out", type=Path, default=Path("docs/images/real_cad.png"))
    p.add_argument("--json", type=Path, default=Path("docs/results/real_cad_vs_builtin.json"))
    p.add_argument("--instrument-dir", type=Path, default=Path("/tmp/tipseg-ambf/instruments/ambf_psm_tool"))
    p.add_argument("--poses", type=int, default=200)
    args = p.parse_args()
    folder = convert(args.ambf, args.instrument_dir)
    real = load_instrument("instruments/ambf_psm_tool", folder.parent.parent)
    builtin = builtin_model("large_needle_driver")
    camera = PinholeCamera(700.0, 700.0, 320.0, 240.0, 640, 480)
    renderer = KinematicsRenderer(RenderConfig(decimation=1, scale=1))
    rng = np.random.default_rng(0)
    ious = {part: [] for part in ("base", "wrist", "tip")}
    for _ in range(args.poses):
        q, cam_pose = _scene(rng)
        poses = forward_kinematics(q)
        a = renderer.render(camera, cam_pose, [ArmState(real, poses, q.jaw)]).labels
        b = renderer.render(camera, cam_pose, [ArmState(builtin, poses, q.jaw)]).labels
        for k, part in enumerate(ious, start=1):
            if ((a == k) | (b == k)).sum() >= 50:
                ious[part].append(float(((a == k) & (b == k)).sum() / ((a == k) | (b == k)).sum()))
    summary = {part: {"median": round(float(np.median(v)), 3), "p10": round(float(np.percentile(v, 10)), 3),
                      "p90": round(float(np.percentile(v, 90)), 3), "poses": len(v)} for part, v in ious.items()}
    record = {"made_by": "docs/images/real_cad.py", "source": "WPI-AIM/ambf " + ADF, "poses": args.poses, "seed": 0,
              "camera": camera.to_dict(), "render": RenderConfig(decimation=1, scale=1).model_dump(),
              "iou_real_vs_builtin": summary, "decimation_notes": real.decimation_notes}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(summary))
    _figure(real, builtin, camera, renderer, args.out)


def _figure(real, builtin, camera, renderer, out: Path) -> None:
    from matplotlib.figure import Figure

    q = PSMJoints(insertion=0.12, roll=0.4, wrist_pitch=np.deg2rad(35), wrist_yaw=np.deg2rad(-25), jaw=np.deg2rad(45))
    poses = forward_kinematics(q)
    wrist = poses["wrist"].position
    cam_pose = look_at(wrist + np.array([0.045, -0.03, -0.02]), wrist + np.array([0.0, 0.0, 0.004]), up=(0.0, 0.0, 1.0))
    fig = Figure(figsize=(10, 4.2))
    for k, (model, title) in enumerate([(real, "real CAD: AMBF dVRK PSM tool (converted)"),
                                        (builtin, "built-in: large_needle_driver")]):
        res = renderer.render(camera, cam_pose, [ArmState(model, poses, q.jaw)])
        ax = fig.add_subplot(1, 2, k + 1)
        ax.imshow(colour_labels(res.labels))
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle("the same kinematics (wrist pitch 35 deg, yaw -25 deg, jaw 45 deg): base blue, wrist yellow, tip red",
                 fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
