"""A real instrument CAD model (AMBF's dVRK PSM tool) as a tipseg instrument, rendered beside the built-in one.

    .venv/bin/python docs/images/real_cad.py AMBF_REPO [--out docs/images/real_cad.png]
        [--json docs/results/real_cad_vs_builtin.json] [--instrument-dir DIR] [--adf ADF.yaml] [--rev COMMIT]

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

Both AMBF layouts are read: ``blender-psm.yaml`` (jaws hinged on the tool pitch link) and the newer
``psm1.yaml`` of the surgical robotics challenge (a ``tool yaw link`` between the pitch link and the
jaws, drawn as the tip's hub; bodies possibly named ``... simple`` or ``tool gripper left/right link``;
the model 10x scaled, detected from the 9.1 mm pitch-to-hinge distance). Joints are found by their
``child:`` field, not by their names; a body or joint that is missing is one line naming the file and
what it has.

The meshes are not committed (they are AMBF's); the picture and the figures are.
"""

from __future__ import annotations

import argparse
import json
import posixpath
import subprocess
from pathlib import Path

import numpy as np
import open3d as o3d
import yaml
from scipy.spatial.transform import Rotation

from tipseg.config import RenderConfig
from tipseg.geometry import PinholeCamera, Pose, look_at
from tipseg.instruments import PSMJoints, builtin_model, forward_kinematics, load_instrument
from tipseg.instruments.kinematics import WRIST_LINK_A
from tipseg.render import ArmState, KinematicsRenderer, colour_labels

ADF = "ambf_models/descriptions/multi-bodies/robots/blender-psm.yaml"
MESHES = "ambf_models/meshes/blender_afmb/psm/high_res"


class Source:
    """An AMBF description (ADF) and its meshes, in a checkout or a bare git directory (read at ``rev``)."""

    def __init__(self, repo: Path, adf: str = ADF, rev: str = "HEAD"):
        self.repo, self.adf, self.rev = repo, adf, rev
        self.bare = not (repo / adf).is_file() and (repo / "HEAD").exists()
        text = self.read(adf).decode("utf-8")
        self.doc = yaml.safe_load(text)
        if not isinstance(self.doc, dict):
            raise SystemExit(f"{repo / adf}: not an AMBF description (a YAML mapping of BODY/JOINT entries)")

    def read(self, rel: str) -> bytes:
        rel = posixpath.normpath(rel)
        if not self.bare:
            path = self.repo / rel
            if not path.is_file():
                raise SystemExit(f"{path}: no such file (AMBF_REPO is a checkout of WPI-AIM/ambf, or give --adf)")
            return path.read_bytes()
        res = subprocess.run(["git", "-C", str(self.repo), "show", f"{self.rev}:{rel}"], check=False,
                             capture_output=True)
        if res.returncode:
            raise SystemExit(f"{self.repo} ({self.rev}): no file {rel} ({res.stderr.decode().strip()})")
        return res.stdout

    def bodies(self) -> list[str]:
        return [k[len("BODY "):] for k in self.doc if isinstance(k, str) and k.startswith("BODY ")]

    def body(self, words: str, required: bool = True) -> str | None:
        """The body whose name contains ``words`` (AMBF's layouts: ``tool roll link``, ``tool roll link simple``)."""
        found = [b for b in self.bodies() if words in b]
        if len(found) > 1:
            found = [b for b in found if b == words] or found[:1]
        if not found and required:
            raise SystemExit(f"{self.adf}: no body named like {words!r} (bodies: {', '.join(self.bodies())})")
        return found[0] if found else None

    def grippers(self) -> list[str]:
        found = sorted(b for b in self.bodies() if "tool gripper" in b)
        if len(found) != 2:
            raise SystemExit(f"{self.adf}: expected two 'tool gripper ...' bodies (the jaws), found {found or 'none'}")
        return found

    def joint_to(self, child: str) -> tuple[str, dict]:
        """``(parent body, joint)`` of the joint whose child is ``child``, found by its ``child:`` field: joint
        names differ between layouts (``tool pitch link-tool gripper1 link`` in blender-psm.yaml, ``tool yaw
        link-tool gripper1 link`` in the newer psm1.yaml, whose bodies may be named ``... simple``)."""
        for key, j in self.doc.items():
            if isinstance(key, str) and key.startswith("JOINT ") and isinstance(j, dict) and \
                    str(j.get("child", "")).removeprefix("BODY ") == child:
                return str(j.get("parent", "")).removeprefix("BODY "), j
        raise SystemExit(f"{self.adf}: no JOINT whose child is BODY {child} (joints: "
                         f"{', '.join(k for k in self.doc if str(k).startswith('JOINT '))})")

    def mesh(self, body: str, scratch: Path) -> Path:
        """The body's high-resolution mesh file (written to ``scratch`` when read from git)."""
        b = self.doc[f"BODY {body}"]
        folder = posixpath.join(posixpath.dirname(self.adf), str(self.doc.get("high resolution path", "")))
        candidates = [posixpath.join(folder, str(b.get("mesh", ""))), f"{MESHES}/{body}.STL"]
        for rel in candidates:
            rel = posixpath.normpath(rel)
            if not self.bare and (self.repo / rel).is_file():
                return self.repo / rel
            if self.bare and subprocess.run(["git", "-C", str(self.repo), "cat-file", "-e", f"{self.rev}:{rel}"],
                                            check=False, capture_output=True).returncode == 0:
                path = scratch / ("raw_" + posixpath.basename(rel).replace(" ", "_"))
                path.write_bytes(self.read(rel))
                return path
        raise SystemExit(f"{self.adf}: no mesh file for BODY {body} (tried {', '.join(candidates)})")


def _body_pose(src: Source, body: str, scale: float = 1.0) -> np.ndarray:
    try:
        loc = src.doc[f"BODY {body}"]["location"]
        o = loc["orientation"]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", [o["r"], o["p"], o["y"]]).as_matrix()  # AMBF: fixed-axis r, p, y
        T[:3, 3] = [scale * float(loc["position"][k]) for k in "xyz"]
    except (KeyError, TypeError) as err:
        raise SystemExit(f"{src.adf}: BODY {body}: no location.position/orientation ({err})") from None
    return T


def _joint_axis(src: Source, child: str) -> np.ndarray:
    """The axis of the joint into ``child``, in AMBF's world at zero joints."""
    parent, j = src.joint_to(child)
    try:
        a = np.array([j["parent axis"][k] for k in "xyz"], float)
    except (KeyError, TypeError):
        raise SystemExit(f"{src.adf}: the joint into BODY {child} has no 'parent axis'") from None
    return _body_pose(src, parent)[:3, :3] @ (a / np.linalg.norm(a))


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def convert(ambf: Path, out: Path, adf: str = ADF, rev: str = "HEAD") -> Path:
    """Write ``out/instrument.yaml`` and the meshes in tipseg's part frames; returns ``out``.

    Both AMBF layouts: blender-psm.yaml (the jaws hinged on the tool pitch link) and the newer psm1.yaml
    (a tool yaw link between, drawn as the tip's hub; bodies possibly named ``... simple`` or ``gripper
    left/right``; the model possibly scaled 10x, detected from the 9.1 mm pitch-to-yaw distance)."""
    src = Source(ambf, adf, rev)
    roll, pitch, yaw = src.body("tool roll link"), src.body("tool pitch link"), src.body("tool yaw link", required=False)
    grippers = src.grippers()
    # AMBF's units: the pitch-axis point (the pitch link's origin) lies 9.1 mm from the jaw hinge (the grippers')
    span = float(np.linalg.norm(_body_pose(src, pitch)[:3, 3] - _body_pose(src, grippers[0])[:3, 3]))
    scale = WRIST_LINK_A / span if span > 0 else 1.0
    scale = 1.0 if abs(np.log10(scale)) < 0.5 else float(10.0 ** round(np.log10(scale)))
    if scale != 1.0:
        print(f"{adf}: the pitch-to-hinge distance is {span:.4g} units, so 1 unit = {scale:g} m")
    ours = forward_kinematics(PSMJoints(insertion=0.12))  # tipseg's part frames at zero joints
    # AMBF's zero pose: the shaft runs from the roll link towards the jaws; the pitch axis is the roll ->
    # pitch joint's axis, through the pitch link's origin; the yaw (jaw hinge) axis goes through the jaws'.
    shaft = _body_pose(src, pitch, scale)[:3, 3] - _body_pose(src, roll, scale)[:3, 3]
    if np.linalg.norm(shaft) < 1e-9:
        raise SystemExit(f"{adf}: BODY {roll} and BODY {pitch} share their origin: the shaft direction is unknown")
    shaft /= np.linalg.norm(shaft)
    pitch_axis = _joint_axis(src, pitch)
    pitch_axis -= shaft * (pitch_axis @ shaft)
    pitch_axis /= np.linalg.norm(pitch_axis)
    # the rotation taking AMBF's (shaft, pitch axis) to ours (base z, wrist z), and the pitch points together
    A = np.stack([shaft, pitch_axis, np.cross(shaft, pitch_axis)], axis=1)
    b_z, w_z = ours["base"].rotation.apply([0, 0, 1]), ours["wrist"].rotation.apply([0, 0, 1])
    B = np.stack([b_z, w_z, np.cross(b_z, w_z)], axis=1)
    Q = B @ A.T
    to_ours = _rigid(Q, ours["base"].position - Q @ _body_pose(src, pitch, scale)[:3, 3])
    hinge_ambf = to_ours @ _body_pose(src, grippers[0], scale)
    offset_mm = 1000 * np.linalg.norm(hinge_ambf[:3, 3] - ours["tip"].position)
    # which gripper is tipseg's upper jaw (hinge +1 opens towards the tip frame's +y)
    tip_y = ours["tip"].rotation.apply([0, 1, 0])
    opening = {g: Q @ np.cross(_joint_axis(src, g), shaft) for g in grippers}
    upper = max(opening, key=lambda g: opening[g] @ tip_y)
    out.mkdir(parents=True, exist_ok=True)
    parts = {roll: "base", pitch: "wrist", **({yaw: "tip"} if yaw else {}), **{g: "tip" for g in grippers}}
    files = {}
    for body, part in parts.items():
        mesh = o3d.io.read_triangle_mesh(str(src.mesh(body, out)))
        if len(mesh.triangles) == 0:
            raise SystemExit(f"{src.adf}: the mesh of BODY {body} has no triangles (an LFS pointer or absent file?)")
        mesh.scale(scale, center=np.zeros(3))
        T = ours[part].inverse().matrix @ to_ours @ _body_pose(src, body, scale)
        mesh.transform(T)
        name = body.replace(" ", "_") + ".stl"
        mesh.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(out / name), mesh)
        files[body] = name
    lower = next(g for g in grippers if g != upper)
    tip = {"upper": files[upper], "lower": files[lower]} | ({"hub": files[yaw]} if yaw else {})
    spec = {"name": "ambf_psm_tool", "units": "m",
            "parts": {"base": files[roll], "wrist": files[pitch], "tip": tip}, "materials": {"base": "shaft"}}
    (out / "instrument.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    print(f"AMBF's jaw hinge lies {offset_mm:.2f} mm from tipseg's tip frame origin; upper jaw = {upper}")
    return out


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
    p.add_argument("--adf", default=ADF, help="the description inside AMBF_REPO (default: %(default)s); e.g. "
                   "ADF/PSMs/LND_420006/psm1.yaml of the surgical robotics challenge")
    p.add_argument("--rev", default="HEAD", help="the commit to read when AMBF_REPO is a bare git directory")
    p.add_argument("--out", type=Path, default=Path("docs/images/real_cad.png"))
    p.add_argument("--json", type=Path, default=Path("docs/results/real_cad_vs_builtin.json"))
    p.add_argument("--instrument-dir", type=Path, default=Path("/tmp/tipseg-ambf/instruments/ambf_psm_tool"))
    p.add_argument("--poses", type=int, default=200)
    args = p.parse_args()
    folder = convert(args.ambf, args.instrument_dir, args.adf, args.rev)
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
