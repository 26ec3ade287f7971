"""Checks that catch real mistakes in a kinematics.csv, each naming the file, the line and the likely cause.

Run by ``tipseg validate`` on every procedure with kinematics:

* **units**: positions are metres. A tip a median of more than ``MAX_CAMERA_DISTANCE_M`` from the camera is
  a log in millimetres (a laparoscope works 3-30 cm from the tissue).
* **jaw**: radians. Above pi it is degrees; for a built-in instrument, outside its range (JAW_RANGE +- 2
  degrees) is an error too.
* **chain** (built-in instruments, whose part frames follow the dVRK chain of tipseg.instruments.kinematics):
  the wrist frame shares the base frame's origin, the tip frame's origin lies WRIST_LINK_A (9.1 mm) from
  it, and the wrist's z axis (the pitch axis) is perpendicular to the shaft (base z). Tolerances: 1 mm
  and 3 degrees, ten times what a log written with 4 decimals in metres and quaternions can lose, and far
  below what a wrong column order, unit or frame gives (centimetres, tens of degrees). When the axes
  fail but pass with each quaternion read as (w, x, y, z), the cause named is w-first quaternions.
* **view**: an arm none of whose wrist and tip geometry is in view in any row set never renders; no arm in
  view at all is a wrong camera pose (or kinematics in another frame than the camera's). The geometry is a
  3 x 3 x 3 grid over the bounding box of the instrument's wrist and tip pieces in each posing frame (jaws
  closed and fully open), 27 points per frame (:func:`view_points`); an arm is in view in a row set when one
  of them lies in front of the camera and projects (pinhole, no distortion) inside the image. Without the
  instrument model (not loaded), the wrist and tip frame origins stand for it.

Written by hand: these are facts of our format and chain, not of any library.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from tipseg.data.kinematics import KinematicsTable
from tipseg.data.problems import ProblemLog, at_line
from tipseg.geometry import PinholeCamera

if TYPE_CHECKING:
    from tipseg.instruments.model import InstrumentModel

MAX_CAMERA_DISTANCE_M = 3.0
CHAIN_TOL_M = 1e-3
CHAIN_TOL_DEG = 3.0
JAW_TOL_DEG = 2.0


#: the part frames' origins: what stands for an arm whose instrument model is not at hand
_ORIGINS = {"wrist": np.zeros((1, 3)), "tip": np.zeros((1, 3))}
_VIEW_CHUNK = 4096  # row sets projected at once


@lru_cache(maxsize=32)
def view_points(model: InstrumentModel) -> dict[str, np.ndarray]:
    """``{posing frame: (27, 3) points in that frame}``: a 3 x 3 x 3 grid over the bounding box of the
    model's wrist and tip pieces posed by that frame, the jaws closed and opened to the top of JAW_RANGE."""
    from tipseg.instruments.kinematics import JAW_RANGE

    by_frame: dict[str, list[np.ndarray]] = {}
    for pc in model.pieces:
        if pc.part not in ("wrist", "tip"):
            continue
        v = np.asarray(pc.mesh.vertices, dtype=np.float64)
        for jaw in ((0.0, JAW_RANGE[1]) if pc.hinge else (0.0,)):
            T = pc.local_transform(jaw)
            by_frame.setdefault(pc.frame or pc.part, []).append(v @ T[:3, :3].T + T[:3, 3])
    out = {}
    for frame, vs in by_frame.items():
        v = np.concatenate(vs)
        if not len(v):
            continue
        axes = [np.linspace(lo, hi, 3) for lo, hi in zip(v.min(0), v.max(0))]
        out[frame] = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return out or dict(_ORIGINS)


def _seen(track, points: dict[str, np.ndarray], world_to_cam: Rotation, cam_p: np.ndarray,
          camera: PinholeCamera) -> bool:
    """Whether some point of ``points`` (per posing frame) lies in front of the camera and inside its image
    in some row set of ``track``; ``world_to_cam`` and ``cam_p`` have one entry per row set or one in all."""
    R_cam = world_to_cam.as_matrix()  # (N or 1, 3, 3)
    n = len(track.timestamps)
    for start in range(0, n, _VIEW_CHUNK):  # bounded memory on long logs; most arms are seen in the first chunk
        rows = slice(start, min(start + _VIEW_CHUNK, n))
        Rc, pc = (R_cam, cam_p) if len(R_cam) == 1 else (R_cam[rows], cam_p[rows])
        for frame, pts in points.items():
            if frame not in track.positions:
                continue
            R = Rotation.from_quat(track.quaternions[frame][rows]).as_matrix()  # (n, 3, 3)
            world = pts @ R.transpose(0, 2, 1) + track.positions[frame][rows, None]  # (n, P, 3)
            p = (world - pc[:, None]) @ Rc.transpose(0, 2, 1)
            z = p[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = camera.fx * p[..., 0] / z + camera.cx
                v = camera.fy * p[..., 1] / z + camera.cy
            if np.any((z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)):
                return True
    return False


def _nearest(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(times, t), 1, max(len(times) - 1, 1))
    if len(times) == 1:
        return np.zeros(len(t), int)
    return np.where(np.abs(times[i - 1] - t) <= np.abs(times[i] - t), i - 1, i)


def _z_axes(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q).apply(np.array([0.0, 0.0, 1.0]))


def _axes_fail(track) -> np.ndarray:
    """Per row set: the wrist's pitch axis is not perpendicular to the shaft (within CHAIN_TOL_DEG)."""
    dot = np.abs(np.sum(_z_axes(track.quaternions["base"]) * _z_axes(track.quaternions["wrist"]), axis=1))
    return dot > np.sin(np.deg2rad(CHAIN_TOL_DEG))


_JAW_HINT = ("; jaw is the opening angle between the two jaws: a gripper or grasper angle of a master console "
             "(JIGSAWS, dVRK MTM) is not the jaw opening, convert or leave the column empty")


def _rows_summary(track, bad: np.ndarray, values: np.ndarray, unit: str) -> str:
    """'273 of 300 row sets (values -120.5 to 95.2 degrees, t=0 to 59.8 s, first at t=0, 0.2, 0.4 s)'."""
    n_jaw = int(np.isfinite(track.jaw).sum())
    ts = track.timestamps[bad]
    first = ", ".join(f"{t:g}" for t in ts[:3]) + (", ..." if len(ts) > 3 else "")
    return (f"{len(bad)} of {n_jaw} row sets (values {values.min():.4g} to {values.max():.4g}{unit}, "
            f"t={ts[0]:g} to {ts[-1]:g} s, first at t={first} s)")


def check_kinematics(table: KinematicsTable, camera: PinholeCamera | None, log: ProblemLog,
                     builtin_types: set[str] | frozenset[str] = frozenset(),
                     models: Mapping[str, InstrumentModel] | None = None) -> None:
    """Report the mistakes of the module docstring in ``table`` (seen by ``camera``) to ``log``.

    ``models`` (instrument type -> model) gives the geometry of the view check; a type without one is
    judged by its wrist and tip frame origins."""
    from tipseg.instruments.kinematics import JAW_RANGE, WRIST_LINK_A

    if (table.camera is None and table.static_camera is None) or not table.arms:
        return
    cam = table.camera
    in_view = {}
    for arm, tr in table.arms.items():
        lines = tr.lines if tr.lines is not None else np.full(len(tr.timestamps), 2)
        itype = tr.instrument_types[0]

        def where(k: int, lines=lines) -> str:
            return at_line(table.path, int(lines[k]))

        if cam is not None:
            c = _nearest(cam.timestamps, tr.timestamps)
            cam_q, cam_p = cam.quaternions["camera"][c], cam.positions["camera"][c]
        else:  # a static camera (camera.yaml)
            cam_q, cam_p = table.static_camera.quaternion[None], table.static_camera.position[None]
        world_to_cam = Rotation.from_quat(cam_q).inv()
        tip_cam = world_to_cam.apply(tr.positions["tip"] - cam_p)
        dist = np.linalg.norm(tip_cam, axis=1)
        if np.median(dist) > MAX_CAMERA_DISTANCE_M:
            log.report(f"arm {arm}: its tip is a median {np.median(dist):.4g} m from the camera; kinematics.csv "
                       "is in metres: positions in millimetres? (divide x, y, z by 1000)", where(0))
            continue
        jaw = tr.jaw
        deg = np.flatnonzero(np.abs(np.nan_to_num(jaw)) > np.pi)
        if len(deg):
            log.report(f"arm {arm}: {_rows_summary(tr, deg, np.abs(jaw[deg]), '')} have a jaw above pi: degrees? "
                       f"(jaw is in radians){_JAW_HINT}", where(deg[0]))
        elif itype in builtin_types:
            lo, hi = (np.rad2deg(v) for v in JAW_RANGE)
            jd = np.rad2deg(np.nan_to_num(jaw, nan=0.0))
            out = np.flatnonzero((jd < lo - JAW_TOL_DEG) | (jd > hi + JAW_TOL_DEG))
            if len(out):
                log.report(f"arm {arm}: {_rows_summary(tr, out, jd[out], ' degrees')} have a jaw outside the "
                           f"{itype}'s range [{lo:.0f}, {hi:.0f}] degrees{_JAW_HINT}", where(out[0]))
        if itype in builtin_types:
            d_bw = np.linalg.norm(tr.positions["wrist"] - tr.positions["base"], axis=1)
            d_wt = np.linalg.norm(tr.positions["tip"] - tr.positions["wrist"], axis=1)
            far = np.flatnonzero((d_bw > CHAIN_TOL_M) | (np.abs(d_wt - WRIST_LINK_A) > CHAIN_TOL_M))
            if len(far):
                k = far[0]
                log.report(f"arm {arm}: base, wrist and tip positions do not follow the {itype}'s chain: base to "
                           f"wrist {1000 * d_bw[k]:.1f} mm (should be 0: both at the pitch axis), wrist to tip "
                           f"{1000 * d_wt[k]:.1f} mm (should be {1000 * WRIST_LINK_A:.1f}); parts swapped or in "
                           "another frame convention? (docs/instruments.md)", where(k))
            else:
                bad = np.flatnonzero(_axes_fail(tr))
                if len(bad):
                    w_first = type(tr)(tr.timestamps, tr.instrument_types, tr.positions,
                                       {p: q[:, [1, 2, 3, 0]] for p, q in tr.quaternions.items()}, tr.jaw, tr.lines)
                    cause = ("quaternions in w-first order? (the columns are qx, qy, qz, qw, scipy's order)"
                             if not _axes_fail(w_first).any() else
                             "the wrist frame's z (pitch axis) must be perpendicular to the shaft (base z)")
                    log.report(f"arm {arm}: the wrist and base rotations do not follow the {itype}'s chain: {cause}",
                               where(bad[0]))
        if camera is not None:
            model = (models or {}).get(itype)
            # the frame origins first (cheap, and on the instrument), then the geometry
            in_view[arm] = (_seen(tr, _ORIGINS, world_to_cam, cam_p, camera)
                            or (model is not None and _seen(tr, view_points(model), world_to_cam, cam_p, camera)))
    if camera is not None and in_view:
        if not any(in_view.values()):
            log.report("the camera sees none of the instruments in any row set (every wrist and tip is behind it or "
                       "outside the image): a wrong camera pose? Camera rows are the camera's pose in the world frame; "
                       "kinematics already in the camera frame need identity camera rows", table.path)
        else:
            for arm in (a for a, seen in in_view.items() if not seen):
                log.report(f"arm {arm} is never in view (its wrist and tip are behind the camera or outside the image "
                           "in every row set): a wrong base frame for this arm?", table.path)
