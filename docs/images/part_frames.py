"""Draw the part frames of the built-in large needle driver (docs/instruments.md, "Part frames").

    .venv/bin/python docs/images/part_frames.py      # writes docs/images/part_frames.png

The instrument is posed by tipseg's forward kinematics (wrist pitch 30 degrees, yaw 20, jaw 40 degrees open)
with the RCM at the origin, and drawn with the base, wrist and tip frames (x red, y green, z blue, 7 mm
arrows labelled x/y/z + the part's initial: xb, yw, zt, ...) at their origins. The upper jaw (hinge +1, turned by -jaw/2 about the tip x axis) is drawn darker.
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from tipseg.instruments import PSMJoints, builtin_model, forward_kinematics

JOINTS = PSMJoints(yaw=0.0, pitch=0.0, insertion=0.12, roll=0.0, wrist_pitch=np.deg2rad(30),
                   wrist_yaw=np.deg2rad(20), jaw=np.deg2rad(40))
COLOURS = {"base": "#9aa7b8", "wrist": "#d9c27a", "tip": "#d98b7a"}


def main(out: Path) -> None:
    model = builtin_model("large_needle_driver")
    poses = forward_kinematics(JOINTS)
    centre = poses["wrist"].position
    fig = Figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    for pc, v, f, T in model.piece_transforms(poses, JOINTS.jaw, decimation=1.0):
        w = (v @ T[:3, :3].T + T[:3, 3] - centre) * 1000  # mm around the pitch axis
        keep = np.linalg.norm(w, axis=1).max() < 60 or pc.part != "base"
        if not keep:
            w = w[np.linalg.norm(w, axis=1) < 25]
        tris = (v @ T[:3, :3].T + T[:3, 3] - centre)[f] * 1000
        tris = tris[np.all(np.linalg.norm(tris, axis=2) < 22, axis=1)]  # the last 22 mm of the shaft
        colour = COLOURS[pc.part] if pc.hinge >= 0 else "#f2c4b8"
        if pc.hinge > 0:
            colour = "#a8503c"
        ax.add_collection3d(Poly3DCollection(tris, facecolor=colour, edgecolor="none", alpha=0.28))
    for part, pose in poses.items():
        o = (pose.position - centre) * 1000
        R = pose.rotation.as_matrix()
        for k, c in enumerate(("red", "green", "blue")):
            ax.quiver(*o, *(7 * R[:, k]), color=c, linewidth=2.2, arrow_length_ratio=0.15)
            ax.text(*(o + 7.8 * R[:, k]), f"{'xyz'[k]}{part[0]}", color=c, fontsize=9, weight="bold")
        offset = {"base": (-9.0, 0.0, -6.0), "wrist": (4.0, 0.0, -6.0), "tip": (3.0, 0.0, 4.0)}[part]
        ax.text(*(o + np.array(offset)), part, fontsize=11, weight="bold")
    lim = 14
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), zlim=(-lim, lim), xlabel="mm", ylabel="mm", zlabel="mm")
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-58)
    ax.set_title("large_needle_driver part frames: x red, y green, z blue (xb = base x, ...); base and wrist share the origin\n"
                 "wrist pitch 30, yaw 20, jaw 40 degrees; upper jaw (hinge +1) dark, lower jaw light", fontsize=9)
    fig.savefig(out, dpi=130, bbox_inches="tight")


if __name__ == "__main__":
    main(Path(__file__).with_name("part_frames.png"))
