"""Where ``tipseg predict`` reads frames from: a dataset procedure, a folder of images, or a video file.

Each source gives the left camera, the kinematics log, the instrument models and an iterator of
``(frame_id, timestamp_s, RGB image or None, problem or None)``; an unreadable frame comes out as
``None`` with the reason, so the run reports it and goes on.

* **procedure**: ``DATASET -p P`` (frames.csv timestamps, the dataset's instruments).
* **folder**: ``FOLDER/`` with ``camera.yaml`` and ``kinematics.csv`` in our format and images
  (``*.png``, ``*.jpg``) in name order; timestamps from ``FOLDER/timestamps.csv`` (``file,timestamp_s``)
  or ``--fps`` (frame k at ``start + k / fps``).
* **video**: ``VIDEO.mp4`` (any format ffmpeg reads) with ``--kinematics`` and ``--camera`` files and
  ``--timestamps`` (one per line, or ``frame,timestamp_s``) or ``--fps``.

Instrument types without ``--instruments`` (a dataset folder whose dataset.yaml lists models) resolve to the
built-in model of the same name.
"""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from tipseg.data.format import read_dataset
from tipseg.errors import TipsegError
from tipseg.instruments import load_instrument
from tipseg.instruments.builtin import BUILTIN_MODELS

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass
class Source:
    name: str
    camera: object  #: PinholeCamera of the left image
    kinematics: object | None  #: KinematicsTable
    instruments: dict
    count: int
    frames: Iterator  #: (frame_id, timestamp_s, image | None, problem | None)
    arms: tuple[str, ...] = ()
    #: what the frames came from (absolute paths and fingerprints); predict.json keeps it so that a rerun into
    #: the same --out resumes only on the same input
    identity: dict | None = field(default=None)
    #: every frame's timestamp (seconds), known before the frames are read (the overlay video's frame rate)
    timestamps: tuple[float, ...] = ()


def file_sha256(path: Path) -> str:
    """The sha256 of a file's bytes (read in blocks); an unreadable file raises TipsegError."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise TipsegError(f"cannot read ({e.strerror or e})", path) from e
    return h.hexdigest()


def _listing_sha256(folder: Path) -> str:
    """The sha256 of a folder's plain files as sorted ``name<TAB>size`` lines (not their bytes: cheap)."""
    rows = sorted(f"{p.name}\t{p.stat().st_size}" for p in folder.iterdir() if p.is_file())
    return hashlib.sha256("\n".join(rows).encode()).hexdigest()


def instrument_models(spec) -> dict:
    """Instrument models from a dataset folder (its dataset.yaml) or a ``{type: InstrumentModel or spec}`` mapping."""
    if spec is None:
        return {}
    if isinstance(spec, (str, Path)):
        return read_dataset(spec).instrument_models()
    return {t: (load_instrument(m) if isinstance(m, str) else m) for t, m in dict(spec).items()}


def _builtin_instruments(types, spec) -> dict:
    if spec is not None:
        return instrument_models(spec)
    out = {}
    for t in sorted(types):
        if t not in BUILTIN_MODELS:
            raise TipsegError(f"instrument type {t!r} is not a built-in model ({', '.join(BUILTIN_MODELS)}); "
                              "pass --instruments DATASET (a dataset folder whose dataset.yaml lists its models)")
        out[t] = load_instrument(f"builtin:{t}")
    return out


def _camera(path: Path):
    from tipseg.data.format import read_camera_yaml
    from tipseg.data.problems import strict

    if not path.is_file():
        raise TipsegError("camera file not found (camera.yaml with a 'left' camera)", path)
    left, _, _ = read_camera_yaml(path, strict())
    return left


def _kinematics(path: Path):
    from tipseg.data import read_kinematics

    if not path.is_file():
        raise TipsegError("kinematics file not found (kinematics.csv in our format)", path)
    return read_kinematics(path)


def _timestamps(path: Path | None, names: list[str], fps: float | None, start: float) -> list[float]:
    if path is not None and path.is_file():
        rows = [r for r in csv.reader(path.read_text().splitlines()) if r and not r[0].startswith("#")]
        if rows and not _is_number(rows[0][-1]):
            rows = rows[1:]  # a header
        if rows and len(rows[0]) >= 2:
            by = {r[0].strip(): float(r[1]) for r in rows}
            missing = [n for n in names if n not in by]
            if missing:
                raise TipsegError(f"no timestamp for {missing[0]} ({len(missing)} frames without one)", path)
            return [by[n] for n in names]
        ts = [float(r[0]) for r in rows]
        if len(ts) < len(names):
            raise TipsegError(f"{len(ts)} timestamps for {len(names)} frames", path)
        return ts[: len(names)]
    if fps is None:
        raise TipsegError("frame timestamps needed: a timestamps.csv (file,timestamp_s) or --fps")
    return [start + k / fps for k in range(len(names))]


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _read(path: Path) -> tuple[np.ndarray | None, str | None]:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None, f"{path}: unreadable image, skipped"
    return np.ascontiguousarray(img[..., ::-1]), None


def procedure_source(dataset, procedure: str, tolerance_s: float) -> Source:
    from tipseg.data.splits import check_procedures

    ds = read_dataset(dataset) if not hasattr(dataset, "procedures") else dataset
    check_procedures(ds, [procedure])
    proc = ds.procedures[procedure]

    def frames():
        for rec in proc.frames:
            img, problem = _read(rec.left)
            yield rec.frame_id, rec.timestamp_s, img, problem

    kin = proc.kinematics if proc.has_kinematics else None  # None: image-only (image-only methods only)
    from tipseg.data.format import FRAMES_CSV, KINEMATICS_CSV

    identity = {"kind": "procedure", "path": str(Path(ds.root).resolve()), "procedure": procedure,
                "frames_csv_sha256": file_sha256(proc.folder / FRAMES_CSV),
                "kinematics_csv_sha256": file_sha256(proc.folder / KINEMATICS_CSV) if kin is not None else None}
    if proc.kinematics_digest is not None:  # calibrated kinematics (--calibration): another input
        identity["calibration"] = proc.kinematics_digest
    return Source(procedure, proc.camera_left, kin, ds.instrument_models(), len(proc.frames), frames(),
                  proc.arms if kin is not None else (), identity, tuple(rec.timestamp_s for rec in proc.frames))


#: frame rate assumed for a folder of images with neither timestamps.csv nor --fps and no kinematics (an
#: image-only method needs no clock; the rate only sets the overlay video's)
IMAGE_ONLY_FPS = 25.0


def _image_camera(path: Path):
    """A nominal camera of an image's size (image-only folders: nothing is projected with it)."""
    from tipseg.geometry import PinholeCamera

    img, problem = _read(path)
    if img is None:
        raise TipsegError(problem)
    h, w = img.shape[:2]
    return PinholeCamera(float(w), float(w), w / 2.0, h / 2.0, w, h)


def folder_source(folder: Path, fps: float | None, start: float, instruments) -> Source:
    """A folder of images with ``kinematics.csv`` and ``camera.yaml`` beside them; without a kinematics.csv,
    the frames alone (for image-only methods), with a nominal camera of the first image's size unless
    camera.yaml is there."""
    kin = _kinematics(folder / "kinematics.csv") if (folder / "kinematics.csv").is_file() else None
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise TipsegError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", folder)
    if kin is None and fps is None and not (folder / "timestamps.csv").is_file():
        fps = IMAGE_ONLY_FPS
    ts = _timestamps(folder / "timestamps.csv", [p.name for p in images], fps, start)

    def frames():
        for p, t in zip(images, ts):
            img, problem = _read(p)
            yield p.stem, t, img, problem

    identity = {"kind": "folder", "path": str(folder.resolve()), "files_sha256": _listing_sha256(folder)}
    if kin is None:  # image-only: predict refuses a method that needs kinematics, naming what to add
        cam = _camera(folder / "camera.yaml") if (folder / "camera.yaml").is_file() else _image_camera(images[0])
        return Source(folder.name, cam, None, {}, len(images), frames(), (), identity, tuple(ts))
    return Source(folder.name, _camera(folder / "camera.yaml"), kin, _builtin_instruments(kin.instrument_types, instruments),
                  len(images), frames(), kin.arm_names, identity, tuple(ts))


def video_source(video: Path, kinematics: Path, camera: Path, timestamps: Path | None, fps: float | None,
                 start: float, instruments) -> Source:
    import imageio_ffmpeg

    kin = _kinematics(kinematics)
    cam = _camera(camera)
    try:
        n_frames, _ = imageio_ffmpeg.count_frames_and_secs(str(video))
    except Exception as err:  # noqa: BLE001 - ffmpeg's many failures are all "cannot read this video"
        raise TipsegError(f"cannot read the video ({str(err).splitlines()[0][:160]})", video) from None
    names = [f"{k:06d}" for k in range(n_frames)]
    ts = _timestamps(timestamps, names, fps, start) if timestamps is not None else _timestamps(None, names, fps, start)

    def frames():
        reader = imageio_ffmpeg.read_frames(str(video), pix_fmt="rgb24")
        meta = next(reader)
        w, h = meta["size"]
        for name, t in zip(names, ts):
            try:
                buf = next(reader)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001
                yield name, t, None, f"{video} frame {name}: unreadable ({err}), skipped"
                continue
            yield name, t, np.frombuffer(buf, np.uint8).reshape(h, w, 3), None

    identity = {"kind": "video", "path": str(video.resolve()), "size": video.stat().st_size,
                "sha256": file_sha256(video), "kinematics": str(kinematics.resolve()),
                "kinematics_sha256": file_sha256(kinematics)}
    return Source(video.stem, cam, kin, _builtin_instruments(kin.instrument_types, instruments), n_frames, frames(),
                  kin.arm_names, identity, tuple(ts))
