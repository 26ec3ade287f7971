"""Draw an instrument's parts and part frames, to check a CAD conversion by eye (``tipseg show --instrument``).

Three orthographic views of the model posed by forward kinematics from an RCM at the origin (shaft along
world z): the whole instrument from the side, and the wrist from the side and from above, 30 mm around
the joints. Parts are filled in their label colours (base blue, wrist yellow, tip red; painter's order),
each part frame's axes are drawn (x red, y green, z blue, 5 mm) with its name, and the joint gaps of
:func:`tipseg.instruments.joints.joint_gaps` are written under the views, those above the tolerance
flagged (WRONG). Matplotlib's Agg canvas only: no window, no display needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tipseg.instruments.joints import JOINT_TOLERANCE_M, joint_gaps
from tipseg.instruments.kinematics import PSMJoints, forward_kinematics
from tipseg.instruments.model import InstrumentModel

PART_COLOURS = {"base": (0.20, 0.45, 0.90), "wrist": (0.95, 0.80, 0.15), "tip": (0.90, 0.20, 0.20)}
AXIS_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")
#: the pose drawn: the wrist bent so pitch and yaw are both visible, jaws open
DRAW_JOINTS = PSMJoints(insertion=0.12, wrist_pitch=np.deg2rad(30), wrist_yaw=np.deg2rad(20), jaw=np.deg2rad(40))


def _view(ax, model: InstrumentModel, poses, jaw, horizontal: int, vertical: int, depth: int, box=None) -> None:
    from matplotlib.collections import PolyCollection

    polys, colours, depths = [], [], []
    for pc, v, f in model.posed_pieces(poses, jaw, decimation=1.0):
        tri = v[f]
        polys.append(tri[:, :, [horizontal, vertical]])
        depths.append(tri[:, :, depth].mean(axis=1))
        shade = 0.75 + 0.25 * (np.arange(len(f)) % 2)  # alternate shades show the triangles' outline
        colours.append(np.asarray(PART_COLOURS[pc.part])[None] * shade[:, None])
    polys, colours, depths = np.concatenate(polys), np.concatenate(colours), np.concatenate(depths)
    order = np.argsort(depths)  # far first (world +depth away from the viewer)
    ax.add_collection(PolyCollection(1000 * polys[order], facecolors=colours[order], edgecolors="none"))
    for name, pose in poses.items():
        o = 1000 * pose.position
        for k in range(3):
            d = 5.0 * pose.rotation.apply(np.eye(3)[k])
            ax.annotate("", xy=(o[horizontal] + d[horizontal], o[vertical] + d[vertical]),
                        xytext=(o[horizontal], o[vertical]),
                        arrowprops={"arrowstyle": "->", "color": AXIS_COLOURS[k], "lw": 1.4})
        ax.plot(o[horizontal], o[vertical], "ko", ms=3)
        dx, dy = {"base": (-4.5, -1.8), "wrist": (0.8, 0.8)}.get(name, (0.8, 0.8))
        ax.text(o[horizontal] + dx, o[vertical] + dy, name, fontsize=7)
    if box is None:
        lo, hi = 1000 * polys.reshape(-1, 2).min(axis=0), 1000 * polys.reshape(-1, 2).max(axis=0)
        pad = 0.05 * (hi - lo).max()
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    else:
        ax.set_xlim(*box[0])
        ax.set_ylim(*box[1])
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[horizontal] + " (mm)", fontsize=8)
    ax.set_ylabel("xyz"[vertical] + " (mm)", fontsize=8)
    ax.tick_params(labelsize=7)


def draw_instrument(model: InstrumentModel, out: str | Path, tolerance_m: float = JOINT_TOLERANCE_M,
                    joints: PSMJoints = DRAW_JOINTS) -> Path:
    """Write the drawing of the module docstring to ``out`` (PNG); returns the path."""
    from matplotlib.figure import Figure

    out = Path(out)
    poses = forward_kinematics(joints)
    centre = 1000 * poses["wrist"].position
    fig = Figure(figsize=(12, 5.2))
    axes = [fig.add_subplot(1, 3, k + 1) for k in range(3)]
    _view(axes[0], model, poses, joints.jaw, 0, 2, 1)
    axes[0].set_title("whole instrument, side (x-z)", fontsize=9)
    for ax, (h, v, d), title in ((axes[1], (0, 2, 1), "wrist, side (x-z)"), (axes[2], (1, 2, 0), "wrist, front (y-z)")):
        _view(ax, model, poses, joints.jaw, h, v, d, box=((centre[h] - 15, centre[h] + 15), (centre[v] - 15, centre[v] + 15)))
        ax.set_title(title, fontsize=9)
    gaps = joint_gaps(model)
    lines = [f"{'WRONG: ' if g.flagged(tolerance_m) else ''}{g}" for g in gaps]
    fig.suptitle(f"{model.name}: wrist pitch {np.rad2deg(joints.wrist_pitch):.0f}, yaw {np.rad2deg(joints.wrist_yaw):.0f}, "
                 f"jaw {np.rad2deg(joints.jaw):.0f} deg; frames: x red, y green, z blue (5 mm)", fontsize=10)
    fig.text(0.01, 0.01, "joint gaps (tolerance %g mm):\n" % (1000 * tolerance_m) + "\n".join(lines), fontsize=8,
             family="monospace", va="bottom", color="#b00000" if any(g.flagged(tolerance_m) for g in gaps) else "black")
    fig.subplots_adjust(bottom=0.30, top=0.88, wspace=0.3)
    out.parent.mkdir(parents=True, exist_ok=True)
    import io

    from tipseg.atomic import write_bytes_atomic
    from tipseg.errors import TipsegError

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=100)  # encoded in memory; written whole or not at all
    except (OSError, ValueError) as e:
        raise TipsegError(f"cannot draw the PNG ({e})", out) from e
    write_bytes_atomic(out, buf.getvalue())  # a failed write raises TipsegError naming ``out``
    return out


def draw_dataset_instrument(dataset: str | Path, instrument_type: str, out: str | Path, overwrite: bool = False
                            ) -> tuple[Path, list[str]]:
    """Draw ``instrument_type`` of a dataset (its dataset.yaml entry, or ``builtin:<model>``), loaded without the
    joint check so a broken model can be seen; returns ``(png, lines about the gaps)``. An existing ``out``
    is replaced only with ``overwrite``; a folder never."""
    from tipseg.errors import TipsegError
    from tipseg.instruments.cad import InstrumentSpec, load_instrument

    root, out = Path(dataset), Path(out)
    if out.is_dir():
        raise TipsegError("is a folder; --out names the PNG file to write", out)
    if out.exists() and not overwrite:
        raise TipsegError("exists (use --overwrite to replace it)", out)
    if out.suffix.lower() != ".png":
        raise TipsegError("--out must name a .png file", out)
    if instrument_type.startswith("builtin:"):
        spec = instrument_type
    else:  # dataset.yaml's instruments mapping (read here: tipseg.data sits above this room)
        import yaml

        try:
            doc = yaml.safe_load((root / "dataset.yaml").read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
            raise TipsegError(f"cannot read dataset.yaml ({' '.join(str(err).split())})", root / "dataset.yaml") from None
        known = (doc or {}).get("instruments") if isinstance(doc, dict) else None
        known = {str(k): str(v) for k, v in known.items()} if isinstance(known, dict) else {}
        if instrument_type not in known:
            raise TipsegError(f"instrument type {instrument_type!r} is not in dataset.yaml (instruments: "
                              f"{', '.join(known) or 'none'}; or give builtin:<model>)", root / "dataset.yaml")
        spec = known[instrument_type]
    model = load_instrument(spec, root, check_joints=False)
    tolerance = JOINT_TOLERANCE_M
    if not spec.startswith("builtin:"):
        from tipseg.config import load_yaml_config

        tolerance = load_yaml_config(InstrumentSpec, root / spec / "instrument.yaml").joint_tolerance_mm / 1000.0
    png = draw_instrument(model, out, tolerance)
    return png, [f"{'wrong: ' if g.flagged(tolerance) else ''}{g}" for g in joint_gaps(model)]
