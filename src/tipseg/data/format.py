"""The on-disk dataset (docs/data-format.md): its file names, records and reader.

Reading parses only the small text files (dataset.yaml, camera.yaml, frames.csv); kinematics.csv is
parsed once per procedure on first use and cached; images and labels are read per frame by
:meth:`Procedure.load_frame`. The checks here (names, rigid transforms, instrument specs) are the writer's
too: :mod:`tipseg.data.writer` writes the format and reads each procedure back with this module.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import yaml

from tipseg.data.kinematics import (
    DEFAULT_TOLERANCE_S,
    PARTS,
    FrameKinematics,
    KinematicsTable,
    read_kinematics,
)
from tipseg.data.labelme import (
    labelme_to_label_map,
)
from tipseg.data.problems import ProblemLog, at_line, inside, read_csv, read_mapping, strict
from tipseg.errors import DataFormatError, TipsegError
from tipseg.geometry import PinholeCamera, Pose
from tipseg.instruments import load_instrument

DATASET_YAML = "dataset.yaml"
CAMERA_YAML = "camera.yaml"
FRAMES_CSV = "frames.csv"
KINEMATICS_CSV = "kinematics.csv"
INSTRUMENTS_DIR = "instruments"
FRAME_COLUMNS: tuple[str, ...] = ("frame", "timestamp_s", "left", "right", "label")
REQUIRED_FRAME_COLUMNS: tuple[str, ...] = ("frame", "timestamp_s", "left")
OPTIONAL_FRAME_COLUMNS: tuple[str, ...] = ("mask",)
DATASET_KEYS = ("name", "parts", "procedures", "instruments", "meta")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def check_name(name: str, what: str) -> str | None:
    """Problem with a frame / procedure / instrument name used as a file name (None when fine)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        return f"{what} {name!r} must start with a letter or digit and use only letters, digits, '_', '.', '-'"
    return None


# ---------------------------------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameRecord:
    """One row of frames.csv; paths are resolved against the procedure folder (None = not given)."""

    frame_id: str
    timestamp_s: float
    left: Path
    right: Path | None
    label: Path | None
    mask: Path | None
    line: int  #: line in frames.csv (header = 1), for messages


@dataclass(frozen=True)
class Frame:
    """A loaded frame."""

    procedure: str
    frame_id: str
    timestamp_s: float
    left: np.ndarray | None  #: (H, W, 3) uint8 RGB (None when not loaded)
    right: np.ndarray | None  #: (H, W, 3) uint8 RGB
    labels: np.ndarray | None  #: (H, W) uint8 0..3 from the LabelMe file
    instances: np.ndarray | None  #: (H, W) int64, arm index (LabelMe group_id), -1 = none
    kinematics: FrameKinematics


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _truncation(data: bytes) -> str | None:
    """Why a PNG or JPEG file is cut short (None when complete or another format). Checked before decoding:
    OpenCV decodes a truncated JPEG into a grey lower part without an error."""
    if data.startswith(_PNG_SIGNATURE):
        i = len(_PNG_SIGNATURE)
        while i + 8 <= len(data):  # walk the chunks: length (4), type (4), data, CRC (4)
            n, kind = int.from_bytes(data[i:i + 4], "big"), data[i + 4:i + 8]
            i += 12 + n
            if kind == b"IEND":
                return None if i <= len(data) else "truncated PNG (the IEND chunk is cut short)"
        return f"truncated PNG ({len(data)} bytes, no IEND chunk)"
    # JPEG: its last scan (0xFF 0xDA) must be followed by the end marker 0xFF 0xD9 (0xFF is escaped in the scan data)
    if data.startswith(b"\xff\xd8") and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        return f"truncated JPEG ({len(data)} bytes, no end-of-image marker after the last scan)"
    return None


def decode_image(data: bytes, what: str = "image") -> np.ndarray | str:
    """Bytes of an image file -> (H, W, 3) uint8 RGB, or why not (a problem without the file name).

    Refused rather than converted: a truncated PNG / JPEG, 16-bit or float pixels, grayscale (one channel,
    or gray + alpha), and an alpha channel that is not fully opaque. An opaque alpha channel is dropped
    (no information is lost). EXIF orientation is not applied: pixels are used as stored."""
    if not data:
        return f"{what} file is empty"
    cut = _truncation(data)
    if cut:
        return f"cannot read {what}: {cut}"
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:  # e.g. more pixels than OpenCV's limit
        return f"cannot read {what} ({' '.join(str(err).split())[-120:]})"
    if img is None:
        return f"cannot read {what} (not an image file, or a corrupt one)"
    if img.dtype != np.uint8:
        return (f"{what} has {img.dtype} pixels ({8 * img.dtype.itemsize}-bit); tipseg reads 8-bit RGB and does not "
                "convert (scale it to 8 bits yourself, e.g. cv2.convertScaleAbs or PIL .convert('RGB'))")
    channels = 1 if img.ndim == 2 else img.shape[2]
    if channels in (1, 2):
        return (f"{what} is grayscale ({channels} channel{'s' if channels == 2 else ''}); tipseg reads 8-bit RGB "
                "and does not convert (an endoscope frame is colour: a mask or a depth map in the wrong folder?)")
    if channels == 4:
        if not (img[..., 3] == 255).all():
            return f"{what} has transparent pixels (an alpha channel below 255); tipseg reads 8-bit RGB"
        img = img[..., :3]
    elif channels != 3:
        return f"{what} has {channels} channels; tipseg reads 8-bit RGB"
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_image(path: Path, size: tuple[int, int] | None = None, what: str | None = None,
               where: str | Path | None = None) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB; ``size`` = (width, height) it must have.

    The one image check, used by loading (render, train) and by ``tipseg validate`` alike: the file is
    decoded in full (:func:`decode_image`). A missing file is reported at ``where`` (e.g. the frames.csv
    line naming it), every other problem at the file itself."""
    path, what = Path(path), f"{what} image" if what else "image"
    data = _read_bytes(path, what, where)
    img = decode_image(data, what)
    if isinstance(img, str):
        raise DataFormatError(img, path)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise DataFormatError(f"{what} is {img.shape[1]}x{img.shape[0]}, camera.yaml says {size[0]}x{size[1]}", path)
    return img


def _read_bytes(path: Path, what: str, where: str | Path | None = None) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DataFormatError(f"{what} {path} does not exist", where or path) from None
    except OSError as err:
        raise DataFormatError(f"cannot read {what} ({err.strerror or err})", path) from None


def read_mask(path: Path, size: tuple[int, int] | None = None, max_value: int | None = None) -> np.ndarray:
    """A single-channel uint8 PNG (masks/<frame>.png or <frame>_arm.png), decoded in full."""
    data = _read_bytes(Path(path), "mask image")
    cut = _truncation(data)
    m = None if cut or not data else cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DataFormatError(f"cannot read mask image{f': {cut}' if cut else ' (empty)' if not data else ''}", path)
    if m.ndim != 2 or m.dtype != np.uint8:
        raise DataFormatError(f"mask must be a single-channel 8-bit PNG, got shape {m.shape} {m.dtype}", path)
    if size is not None and (m.shape[1], m.shape[0]) != tuple(size):
        raise DataFormatError(f"mask is {m.shape[1]}x{m.shape[0]}, camera.yaml says {size[0]}x{size[1]}", path)
    if max_value is not None and m.size and int(m.max()) > max_value:
        raise DataFormatError(f"mask values must be 0..{max_value}, found {int(m.max())}", path)
    return m


def arm_mask_path(mask: Path) -> Path:
    """masks/<frame>.png -> masks/<frame>_arm.png."""
    return mask.with_name(mask.stem + "_arm" + mask.suffix)


class Procedure:
    """One procedure folder: cameras, frame records and (lazily parsed, cached) kinematics."""

    def __init__(self, name: str, folder: Path, dataset_root: Path, camera_left: PinholeCamera | None,
                 camera_right: PinholeCamera | None, T_left_right: np.ndarray | None, frames: list[FrameRecord],
                 instrument_types: tuple[str, ...] | None, static_camera: Pose | None = None):
        self.name = name
        self.static_camera = static_camera  #: camera.yaml's static camera pose, if it gives one
        self.folder = folder
        self.dataset_root = dataset_root
        self.camera_left = camera_left
        self.camera_right = camera_right
        self.T_left_right = T_left_right
        self.frames = frames
        self.instrument_types = instrument_types
        self._index = {f.frame_id: i for i, f in enumerate(frames)}
        #: the hash of the calibration applied to this procedure's kinematics (KinematicsTable.transform), which
        #: render cache keys and the dataset fingerprint take; None: the kinematics as logged
        self.kinematics_digest: str | None = None

    def __repr__(self) -> str:
        return f"Procedure({self.name!r}, {len(self.frames)} frames)"

    @property
    def has_kinematics(self) -> bool:
        """False for an image-only procedure (no kinematics.csv, e.g. imported from EndoVis masks)."""
        return (self.folder / KINEMATICS_CSV).is_file()

    @cached_property
    def kinematics(self) -> KinematicsTable:
        """The parsed kinematics.csv (parsed on first use, then cached)."""
        if not self.has_kinematics:
            raise DataFormatError(f"procedure {self.name} has no {KINEMATICS_CSV}: it is image-only (fine for "
                                  f"image-only methods and scoring)", self.folder / KINEMATICS_CSV)
        return read_kinematics(self.folder / KINEMATICS_CSV, self.instrument_types, static_camera=self.static_camera)

    @property
    def arms(self) -> tuple[str, ...]:
        """Arm names in name order; arm index i (LabelMe group_id, instance id) is ``arms[i]``."""
        return self.kinematics.arm_names

    def record(self, frame: int | str) -> FrameRecord:
        """A frame record by index (int) or frame id (str)."""
        if isinstance(frame, str):
            if frame not in self._index:
                raise TipsegError(f"procedure {self.name} has no frame {frame!r}", self.folder / FRAMES_CSV)
            return self.frames[self._index[frame]]
        try:
            return self.frames[frame]
        except IndexError:
            raise TipsegError(f"procedure {self.name} has {len(self.frames)} frames, no index {frame}",
                              self.folder / FRAMES_CSV) from None

    def frame_kinematics(self, timestamp_s: float, tolerance_s: float = DEFAULT_TOLERANCE_S,
                         where: str | None = None, logged: bool = False) -> FrameKinematics:
        """The kinematics matched to ``timestamp_s`` (calibrated, if a calibration is attached, unless ``logged``)."""
        return self.kinematics.match(timestamp_s, tolerance_s, where, logged=logged)

    def _where(self, rec: FrameRecord) -> str:
        return f"{at_line(self.folder / FRAMES_CSV, rec.line)} (frame {rec.frame_id})"

    def load_frame(self, frame: int | str, tolerance_s: float = DEFAULT_TOLERANCE_S, *, load_left: bool = True,
                   load_right: bool = True, load_labels: bool = True) -> Frame:
        """Images, LabelMe labels and matched kinematics of one frame (by index or frame id); an image not
        asked for (``load_left`` / ``load_right`` False) is not read and is None."""
        rec = self.record(frame)
        kin = self.frame_kinematics(rec.timestamp_s, tolerance_s, self._where(rec)) if self.has_kinematics else None
        cam = self.camera_left
        where = self._where(rec)
        left = read_image(rec.left, (cam.width, cam.height), "left", where) if load_left else None
        right = None
        if load_right and rec.right is not None:
            rcam = self.camera_right or cam
            right = read_image(rec.right, (rcam.width, rcam.height), "right", where)
        labels = instances = None
        if load_labels and rec.label is not None:
            labels, instances = labelme_to_label_map(rec.label, cam.height, cam.width, dataset_root=self.dataset_root,
                                                     arms=self.arms if self.has_kinematics else None)
        return Frame(self.name, rec.frame_id, rec.timestamp_s, left, right, labels, instances, kin)

    def load_mask(self, frame: int | str) -> tuple[np.ndarray, np.ndarray | None] | None:
        """The optional exact masks ``(labels uint8, instances int64 with -1 = none)``; None if not written."""
        rec = self.record(frame)
        if rec.mask is None:
            return None
        size = (self.camera_left.width, self.camera_left.height)
        labels = read_mask(rec.mask, size, max_value=3)
        arm = arm_mask_path(rec.mask)
        inst = read_mask(arm, size).astype(np.int64) - 1 if arm.exists() else None
        return labels, inst


@dataclass
class Dataset:
    name: str
    root: Path
    instruments: dict[str, str]
    procedures: dict[str, Procedure] = field(default_factory=dict)
    parts: tuple[str, ...] = PARTS
    meta: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        return f"Dataset({self.name!r}, procedures={list(self.procedures)})"

    def instrument_models(self) -> dict:
        """``{instrument type: InstrumentModel}`` of dataset.yaml's instruments (built-in or the dataset's CAD)."""
        return {t: load_instrument(spec, self.root) for t, spec in self.instruments.items()}


# ---------------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------------
def _load_yaml(path: Path, log: ProblemLog) -> dict | None:
    return read_mapping(path, yaml.safe_load, (yaml.YAMLError,), "YAML", log)


def _camera(d, key: str, path: Path, log: ProblemLog) -> PinholeCamera | None:
    if not isinstance(d, dict):
        log.report(f"{key}: expected a mapping with fx, fy, cx, cy, width, height", path)
        return None
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in d]
    if missing:
        log.report(f"{key}: missing {', '.join(missing)}", path)
        return None
    extra = sorted(set(d) - {"fx", "fy", "cx", "cy", "width", "height", "distortion"})
    if extra:
        log.report(f"{key}: unknown field(s) {', '.join(map(str, extra))} (accepted: fx, fy, cx, cy, width, height, "
                   "distortion)", path)
        return None
    dist = d.get("distortion")
    if dist is not None and (not isinstance(dist, list) or len(dist) not in (4, 5) or any(
            isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) for c in dist)):
        log.report(f"{key}.distortion is {dist!r}; expected OpenCV's [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]", path)
        return None
    for k in ("fx", "fy", "cx", "cy"):
        v = d[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            log.report(f"{key}.{k} is {v!r}, not a finite number", path)
            return None
    for k in ("width", "height"):
        if isinstance(d[k], bool) or not isinstance(d[k], int) or d[k] <= 0:
            log.report(f"{key}.{k} is {d[k]!r}, not a positive integer", path)
            return None
    if d["fx"] <= 0 or d["fy"] <= 0:
        log.report(f"{key}: fx and fy must be positive", path)
        return None
    camera = PinholeCamera.from_dict(d)
    if camera.distorted:
        try:  # a model that folds over inside the image (checked at a quarter of the size: the same field of view)
            camera.scaled(0.25).pinhole_canvas()
        except ValueError as e:
            log.report(f"{key}.{e}", path)
            return None
    return camera


def check_rigid(T, where: str | Path, log: ProblemLog, name: str = "T_left_right", tol: float = 1e-4) -> np.ndarray | None:
    """A 4x4 rigid transform (rotation orthonormal with det +1 within ``tol``, last row 0 0 0 1)."""
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError):
        log.report(f"{name} must be a 4x4 list of numbers", where)
        return None
    if M.shape != (4, 4) or not np.isfinite(M).all():
        log.report(f"{name} must be a 4x4 matrix of finite numbers (got shape {M.shape})", where)
        return None
    R = M[:3, :3]
    if (not np.allclose(M[3], [0, 0, 0, 1], atol=tol) or not np.allclose(R.T @ R, np.eye(3), atol=tol)
            or np.linalg.det(R) < 0):
        log.report(f"{name} is not a rigid transform (rotation must be orthonormal, last row 0 0 0 1)", where)
        return None
    return M


def read_camera_yaml(path: Path, log: ProblemLog):
    """``(left, right | None, T_left_right | None)`` from camera.yaml."""
    data = _load_yaml(path, log)
    if data is None:
        return None, None, None
    extra = sorted(set(data) - {"left", "right", "T_left_right", "pose", "kinematics_frame"})
    if extra:
        log.report(f"unknown key(s) {', '.join(map(str, extra))} (expected left, right, T_left_right, and for a "
                   "static camera pose or kinematics_frame)", path)
    if "left" not in data:
        log.report("missing 'left' camera", path)
        left = None
    else:
        left = _camera(data["left"], "left", path, log)
    right = _camera(data["right"], "right", path, log) if data.get("right") is not None else None
    T = check_rigid(data["T_left_right"], path, log) if data.get("T_left_right") is not None else None
    return left, right, T


def read_static_camera(path: Path, log: ProblemLog) -> Pose | None:
    """The static camera of camera.yaml, if it gives one, instead of camera rows in kinematics.csv.

    ``pose: {x, y, z, qx, qy, qz, qw}`` (the left camera's pose in the world frame, kinematics.csv's
    column names), or ``kinematics_frame: camera`` (the kinematics are already in the camera frame: the
    identity pose). Either means kinematics.csv has no camera rows."""
    data = _load_yaml(path, log) if path.is_file() else None
    if not data:
        return None
    frame, pose = data.get("kinematics_frame"), data.get("pose")
    if frame is not None and frame not in ("camera", "world"):
        log.report(f"kinematics_frame: {frame!r}; expected camera (kinematics already in the camera frame) or world",
                   path)
        return None
    if frame == "camera":
        if pose is not None:
            log.report("kinematics_frame: camera and a pose: give one (the camera frame's pose is the identity)", path)
        return Pose.identity()
    if pose is None:
        return None
    keys = ("x", "y", "z", "qx", "qy", "qz", "qw")
    if not isinstance(pose, dict) or sorted(pose) != sorted(keys):
        log.report(f"pose: expected a mapping with exactly {', '.join(keys)} (metres, unit quaternion x, y, z, w)", path)
        return None
    try:
        vals = [float(pose[k]) for k in keys]
        return Pose(vals[:3], vals[3:])
    except (TypeError, ValueError, TipsegError) as err:
        log.report(f"pose: {err}", path)
        return None


def _frame_path(folder: Path, dataset_root: Path, rel: str, column: str, where: str, log: ProblemLog) -> Path | None:
    rel = rel.strip()
    if not rel:
        return None
    p = folder / rel
    if not inside(p, dataset_root):
        log.report(f"{column} path {rel!r} escapes the dataset folder {dataset_root} (or is not a valid path)", where)
        return None
    return p


def read_frames_csv(path: Path, folder: Path, dataset_root: Path, log: ProblemLog) -> list[FrameRecord]:
    reader = read_csv(path, "frames", log)
    if reader is None:
        return []
    frames: list[FrameRecord] = []
    seen: dict[str, int] = {}
    header = [h.strip() for h in next(reader, [])]
    missing = [c for c in REQUIRED_FRAME_COLUMNS if c not in header]
    unknown = [c for c in header if c not in FRAME_COLUMNS + OPTIONAL_FRAME_COLUMNS]
    if missing or unknown or len(set(header)) != len(header):
        bits = ([f"missing column(s) {', '.join(missing)}"] if missing else []) + (
            [f"unknown column(s) {', '.join(unknown)}"] if unknown else [])
        log.report("; ".join(bits or ["repeated columns"]) + f" (header must be {','.join(FRAME_COLUMNS)}[,mask])",
                  at_line(path, 1))
        return []
    col = {c: header.index(c) for c in header}
    for line, row in enumerate(reader, start=2):
        where = at_line(path, line)
        if len(row) != len(header):
            log.report(f"{len(row)} fields, the header has {len(header)}", where)
            continue
        fid = row[col["frame"]].strip()
        bad = check_name(fid, "frame")
        if bad:
            log.report(bad, where)
            continue
        if fid in seen:
            log.report(f"frame {fid!r} is listed twice (first on line {seen[fid]})", where)
            continue
        seen[fid] = line
        try:
            t = float(row[col["timestamp_s"]])
        except ValueError:
            t = math.nan
        if not math.isfinite(t):
            log.report(f"timestamp_s is {row[col['timestamp_s']]!r}, not a finite number", where)
            continue
        paths = {}
        for c in ("left", "right", "label", "mask"):
            paths[c] = _frame_path(folder, dataset_root, row[col[c]], c, where, log) if c in col else None
        if paths["left"] is None:
            if "left" in col and not row[col["left"]].strip():
                log.report("left image path is empty", where)
            continue
        frames.append(FrameRecord(fid, t, paths["left"], paths["right"], paths["label"], paths["mask"], line))
    return frames


def read_procedure(name: str, folder: Path, dataset_root: Path, instrument_types=None,
                   log: ProblemLog | None = None) -> Procedure:
    log = strict() if log is None else log
    if not folder.is_dir():
        log.report(f"procedures: folder {name!r} does not exist ({folder})", dataset_root / DATASET_YAML)
        return Procedure(name, folder, dataset_root, None, None, None, [], instrument_types)
    left, right, T = read_camera_yaml(folder / CAMERA_YAML, log)
    frames = read_frames_csv(folder / FRAMES_CSV, folder, dataset_root, log)
    if not (folder / KINEMATICS_CSV).is_file() and (instrument_types is None or len(instrument_types)):
        log.report("file not found (a dataset with instruments has one per procedure; an image-only dataset "
                   "has instruments: {} in dataset.yaml)", folder / KINEMATICS_CSV)
    types = None if instrument_types is None else tuple(instrument_types)
    return Procedure(name, folder, dataset_root, left, right, T, frames, types,
                     read_static_camera(folder / CAMERA_YAML, log))


def check_instrument_specs(data, path: Path, log: ProblemLog) -> dict[str, str]:
    """dataset.yaml's ``instruments`` mapping, its bad entries reported to ``log`` and left out."""
    if not isinstance(data, dict):  # {} is an image-only dataset's (no kinematics, nothing to render)
        log.report("instruments: expected a mapping {type: 'builtin:<model>' | 'instruments/<type>'} "
                   "({} for an image-only dataset)", path)
        return {}
    out = {}
    for k, v in data.items():
        bad = check_name(k, "instrument type")
        if bad:
            log.report(f"instruments: {bad}", path)
        elif not isinstance(v, str) or not v.startswith(("builtin:", INSTRUMENTS_DIR + "/")):
            log.report(f"instruments.{k}: {v!r} is neither 'builtin:<model>' nor '{INSTRUMENTS_DIR}/<type>'", path)
        elif not v.startswith("builtin:") and not inside(path.parent / v, path.parent / INSTRUMENTS_DIR):
            log.report(f"instruments.{k}: {v!r} escapes the dataset's {INSTRUMENTS_DIR}/ folder", path)
        else:
            out[k] = v
    return out


def read_dataset(root: str | Path, log: ProblemLog | None = None) -> Dataset:
    """Read dataset.yaml and each procedure's camera.yaml and frames.csv (kinematics on first use)."""
    root = Path(root)
    log = strict() if log is None else log
    path = root / DATASET_YAML
    if not root.is_dir():
        log.report("dataset folder does not exist", root)
        return Dataset("", root, {})
    data = _load_yaml(path, log)
    if data is None:
        return Dataset("", root, {})
    unknown = sorted(set(map(str, data)) - set(DATASET_KEYS))
    if unknown:
        log.report(f"unknown key(s) {', '.join(unknown)} (expected {', '.join(DATASET_KEYS)})", path)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        log.report(f"name: expected a non-empty string, got {name!r}", path)
        name = root.name
    parts = data.get("parts", list(PARTS))
    if not isinstance(parts, list) or parts != list(PARTS):
        log.report(f"parts must be [{', '.join(PARTS)}], got {parts!r}", path)
    instruments = check_instrument_specs(data.get("instruments"), path, log)
    meta = data.get("meta") or {}
    if not isinstance(meta, dict):
        log.report("meta: expected a mapping", path)
        meta = {}
    ds = Dataset(name, root, instruments, parts=PARTS, meta=meta)
    procs = data.get("procedures")
    if not isinstance(procs, list) or not procs:
        log.report("procedures: expected a non-empty list of procedure folder names", path)
        return ds
    # no type check when the list itself is broken; () for an image-only dataset (instruments: {})
    known = tuple(instruments) if instruments or data.get("instruments") == {} else None
    for p in procs:
        bad = check_name(p, "procedure") if p != INSTRUMENTS_DIR else f"procedure may not be named {INSTRUMENTS_DIR!r}"
        if bad or p in ds.procedures:
            log.report(f"procedures: {bad or f'{p!r} is listed twice'}", path)
            continue
        ds.procedures[p] = read_procedure(p, root / p, root, known, log)
    return ds


def require_kinematics(dataset: Dataset, procedures, label: str, image_only: Sequence[str] = ()) -> None:
    """Refuse, in one line, a method that needs kinematics on procedures that have none; the message names
    the ``image_only`` methods (the caller's registry: tipseg.models.IMAGE_ONLY_LABELS) that would do."""
    missing = [p for p in procedures if p in dataset.procedures and not dataset.procedures[p].has_kinematics]
    if missing:
        others = f"; image-only methods: {', '.join(image_only)}" if image_only else ""
        raise TipsegError(f"{label} needs kinematics, but {', '.join(missing)} {'has' if len(missing) == 1 else 'have'} "
                          f"no {KINEMATICS_CSV} (an image-only dataset){others}", dataset.root / missing[0] / KINEMATICS_CSV)
