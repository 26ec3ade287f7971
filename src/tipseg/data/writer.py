"""Writing a dataset in our format (docs/data-format.md): :class:`DatasetWriter` and :class:`ProcedureWriter`.

Writing goes through :class:`DatasetWriter`, which builds the dataset in a hidden folder next to the
target and renames it into place only when its ``with`` block succeeds, so a failed run leaves nothing
half-written. Procedures are written by :class:`ProcedureWriter`, in the same process or in worker
processes (each writes only its own procedure folder and marks it complete on :meth:`~ProcedureWriter.close`).
Every procedure is read back (:mod:`tipseg.data.format`) before the dataset is renamed into place.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Self

import cv2
import numpy as np
import yaml

from tipseg.atomic import write_json_atomic
from tipseg.data.format import (
    CAMERA_YAML,
    DATASET_YAML,
    FRAME_COLUMNS,
    FRAMES_CSV,
    INSTRUMENTS_DIR,
    KINEMATICS_CSV,
    check_instrument_specs,
    check_name,
    check_rigid,
    read_procedure,
)
from tipseg.data.kinematics import PARTS, KinematicsRow, check_row_fields, read_kinematics, write_kinematics
from tipseg.data.labelme import label_map_to_labelme, write_labelme
from tipseg.data.problems import strict
from tipseg.errors import DataFormatError, TipsegError
from tipseg.geometry import PinholeCamera, Pose
from tipseg.lockfile import OwnerLock, pid_exists

COMPLETE_MARKER = ".complete"  #: a procedure folder's files are all written (removed when the dataset is)


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise TipsegError("could not write image", path)


def _as_matrix(T) -> np.ndarray | None:
    if T is None:
        return None
    return T.matrix if isinstance(T, Pose) else np.asarray(T, dtype=np.float64)


class ProcedureWriter:
    """Writes one procedure folder; usable from a worker process with ``DatasetWriter.procedure_folder(name)``.

    ``instrument_types``: the allowed ``instrument_type`` values (the dataset's ``instruments`` keys), checked
    as rows are added (``DatasetWriter`` checks them again when it finalises).
    """

    def __init__(self, folder: str | Path, camera_left: PinholeCamera, camera_right: PinholeCamera | None = None,
                 T_left_right: Pose | np.ndarray | None = None, *, instrument_types=None, image_only: bool = False,
                 kinematics_in_camera_frame: bool = False):
        self.folder = Path(folder)
        self.image_only = image_only  #: no kinematics.csv (images and labels only)
        #: the kinematics rows are in the camera frame: camera.yaml says so and there are no camera rows
        self.kinematics_in_camera_frame = kinematics_in_camera_frame
        if self.folder.exists() and any(self.folder.iterdir()):
            raise TipsegError("procedure folder already exists and is not empty", self.folder)
        if not isinstance(camera_left, PinholeCamera) or (camera_right is not None and
                                                          not isinstance(camera_right, PinholeCamera)):
            raise TipsegError("camera_left / camera_right must be PinholeCamera objects", self.folder)
        self.camera_left, self.camera_right = camera_left, camera_right
        self.T_left_right = check_rigid(_as_matrix(T_left_right), self.folder, strict()) \
            if T_left_right is not None else None
        self.instrument_types = None if instrument_types is None else set(instrument_types)
        self._rows: list[KinematicsRow] = []
        self._frames: list[tuple] = []
        self._ids: set[str] = set()
        self.closed = False
        self.folder.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        return False

    def _check_open(self):
        if self.closed:
            raise TipsegError("procedure writer is already closed", self.folder)

    def add_kinematics(self, timestamp_s: float, arm: str, instrument_type: str, part: str, pose: Pose,
                       jaw: float | None = None) -> None:
        self._check_open()
        where = f"{self.folder / KINEMATICS_CSV} (t={timestamp_s}, arm {arm}, part {part})"
        if self.image_only:
            raise DataFormatError("an image-only procedure has no kinematics", where)
        bad = check_row_fields(arm, instrument_type, part, None if jaw is None else float(jaw), self.instrument_types)
        if not isinstance(pose, Pose):
            bad.append(f"pose must be a tipseg.geometry.Pose, got {type(pose).__name__}")
        elif not np.isfinite(pose.position).all():
            bad.append("pose position is not finite")
        if not math.isfinite(float(timestamp_s)):
            bad.append(f"timestamp_s is {timestamp_s}")
        if bad:
            raise DataFormatError("; ".join(bad), where)
        self._rows.append(KinematicsRow(float(timestamp_s), arm, instrument_type, part, pose,
                                        None if jaw is None else float(jaw)))

    def add_frame(self, frame_id: str | int, timestamp_s: float, left_rgb: np.ndarray, right_rgb: np.ndarray | None = None,
                  labels: np.ndarray | None = None, instances: np.ndarray | None = None) -> str:
        """Write a frame's images, LabelMe labels and exact masks; returns the frame id.

        An int ``frame_id`` becomes a 6-digit zero-padded id. ``labels``: (H, W) 0..3 visible part map;
        ``instances``: (H, W) ints, -1 = none, else the arm index (LabelMe group_id).
        """
        self._check_open()
        fid = f"{frame_id:06d}" if isinstance(frame_id, (int, np.integer)) else str(frame_id)
        where = f"{self.folder / FRAMES_CSV} (frame {fid})"
        bad = check_name(fid, "frame")
        if bad or fid in self._ids:
            raise DataFormatError(bad or "frame id is added twice", where)
        if not math.isfinite(float(timestamp_s)):
            raise DataFormatError(f"timestamp_s is {timestamp_s}", where)
        cam = self.camera_left
        H, W = cam.height, cam.width

        def check_rgb(img, c: PinholeCamera, what: str):
            img = np.asarray(img)
            if img.shape != (c.height, c.width, 3) or img.dtype != np.uint8:
                raise DataFormatError(f"{what} must be ({c.height}, {c.width}, 3) uint8 RGB, got {img.shape} {img.dtype}",
                                      where)
            return img

        left_rgb = check_rgb(left_rgb, cam, "left_rgb")
        if right_rgb is not None:
            right_rgb = check_rgb(right_rgb, self.camera_right or cam, "right_rgb")
        if labels is not None:
            labels = np.asarray(labels)
            if labels.shape != (H, W) or labels.dtype.kind not in "ui" or labels.min() < 0 or labels.max() > 3:
                raise DataFormatError(f"labels must be ({H}, {W}) integers in 0..3, got {labels.shape} {labels.dtype}",
                                      where)
            labels = labels.astype(np.uint8)
        if instances is not None:
            if labels is None:
                raise DataFormatError("instances given without labels", where)
            instances = np.asarray(instances)
            if instances.shape != (H, W) or instances.dtype.kind not in "ui" or instances.min() < -1 \
                    or instances.max() > 254:
                raise DataFormatError(f"instances must be ({H}, {W}) integers in -1..254, got {instances.shape} "
                                      f"{instances.dtype}", where)
        left_rel = f"left/{fid}.png"
        _write_png(self.folder / left_rel, cv2.cvtColor(left_rgb, cv2.COLOR_RGB2BGR))
        right_rel = label_rel = mask_rel = ""
        if right_rgb is not None:
            right_rel = f"right/{fid}.png"
            _write_png(self.folder / right_rel, cv2.cvtColor(right_rgb, cv2.COLOR_RGB2BGR))
        if labels is not None:
            label_rel, mask_rel = f"labels/{fid}.json", f"masks/{fid}.png"
            doc = label_map_to_labelme(labels, instances, f"../{left_rel}", H, W)
            (self.folder / "labels").mkdir(exist_ok=True)
            write_labelme(self.folder / label_rel, doc)
            _write_png(self.folder / mask_rel, labels)
            if instances is not None:
                _write_png(self.folder / f"masks/{fid}_arm.png", (instances + 1).astype(np.uint8))
        self._ids.add(fid)
        self._frames.append((fid, float(timestamp_s), left_rel, right_rel, label_rel, mask_rel))
        return fid

    def close(self) -> None:
        """Write camera.yaml, frames.csv, kinematics.csv (sorted by timestamp), then the completion marker."""
        if self.closed:
            return
        cam = {"left": self.camera_left.to_dict()}
        if self.camera_right is not None:
            cam["right"] = self.camera_right.to_dict()
        if self.T_left_right is not None:
            cam["T_left_right"] = [[float(v) for v in r] for r in self.T_left_right]
        if self.kinematics_in_camera_frame:
            cam["kinematics_frame"] = "camera"
        (self.folder / CAMERA_YAML).write_text(yaml.safe_dump(cam, sort_keys=False, default_flow_style=None))
        with_mask = any(f[5] for f in self._frames)
        with (self.folder / FRAMES_CSV).open("w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(list(FRAME_COLUMNS) + (["mask"] if with_mask else []))
            for fid, t, *paths in self._frames:
                w.writerow([fid, repr(t), *(paths if with_mask else paths[:3])])
        if not self.image_only:
            write_kinematics(self.folder / KINEMATICS_CSV, self._rows)
            # the written files must read back (catches e.g. an incomplete row set) before marking complete
            read_kinematics(self.folder / KINEMATICS_CSV, self.instrument_types,
                            static_camera=Pose.identity() if self.kinematics_in_camera_frame else None)
        (self.folder / COMPLETE_MARKER).write_text("")
        self.closed = True


class DatasetWriter:
    """Builds a dataset in a hidden temp folder next to ``root``; renamed into place on success.

    ``instruments``: ``{type: "builtin:<model>" | "instruments/<type>"}`` (see :meth:`add_instrument`).
    ``overwrite``: replace an existing dataset at ``root`` (a non-empty folder that is not a dataset is
    never replaced). ``meta``: free-form mapping stored under ``meta`` in dataset.yaml (e.g. generator seed).

    One writer per ``root`` at a time: inside the ``with`` block ``.<root name>.lock`` beside ``root``
    names this process (pid, hostname, boot id, process start time: :mod:`tipseg.lockfile`); a second writer is
    refused with a one-line error naming that process, and a lock left by a process that is gone is
    taken over with a warning.

    ``resume_key`` (a name, e.g. a hash of the generator's config): the temp folder is
    ``.<root name>.partial-<key>`` and a failure or an interruption keeps the procedures finished in it
    (:meth:`finish_procedure`); the next writer with the same key reuses them (:meth:`finished`) and
    removes everything half-written. Without one, the temp folder is unique to this process and is
    removed on failure. Either way, temp folders of ``root`` left by processes that are gone (another key,
    an older version) are removed with a warning. ``warn``: where such messages go (default
    :func:`warnings.warn`).
    """

    PARTIAL = ".partial-"
    FINISHED_DIR = ".finished"

    def __init__(self, root: str | Path, name: str, instruments: Mapping[str, str], overwrite: bool = False,
                 meta: Mapping | None = None, resume_key: str | None = None, warn=None):
        self.root = Path(root)
        self.name = name
        self.instruments = dict(instruments)
        self.overwrite = overwrite
        self.meta = dict(meta or {})
        self.resume_key = resume_key
        self.path: Path | None = None  #: the temp folder being written (valid inside the ``with`` block)
        self._writers: dict[str, ProcedureWriter] = {}
        self._reused: dict[str, dict] = {}
        self._lock = None
        self._warn = warn or (lambda m: warnings.warn(m, stacklevel=3))
        if not name or not isinstance(name, str):
            raise TipsegError("dataset name must be a non-empty string", self.root)
        if resume_key is not None and check_name(resume_key, "resume key"):
            raise TipsegError(check_name(resume_key, "resume key"), self.root)
        specs = check_instrument_specs(self.instruments, self.root / DATASET_YAML, strict())
        self.instruments = specs

    def _check_target(self) -> None:
        if not self.root.exists():
            return
        if not self.root.is_dir():
            raise TipsegError("exists and is not a folder", self.root)
        if not any(self.root.iterdir()):
            return
        if not (self.root / DATASET_YAML).is_file():
            raise TipsegError(f"folder is not empty and holds no {DATASET_YAML}; refusing to replace it", self.root)
        if not self.overwrite:
            raise TipsegError("a dataset already exists here (use overwrite=True / --overwrite to replace it)", self.root)

    def __enter__(self) -> Self:
        self._check_target()
        self.root.parent.mkdir(parents=True, exist_ok=True)
        lock = OwnerLock(self.root.parent / f".{self.root.name}.lock", self.root, self._warn)
        lock.acquire()
        try:
            self._check_target()  # another writer may have finished while we waited for the lock
            prefix = f".{self.root.name}{self.PARTIAL}"
            if self.resume_key is None:
                self.path = self.root.parent / f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"
            else:
                self.path = self.root.parent / f"{prefix}{self.resume_key}"
            self._remove_stale(prefix)
            if self.path.is_dir():
                self._resume()
            else:
                self.path.mkdir()
        except BaseException:
            self.path = None
            lock.release()
            raise
        self._lock = lock
        return self

    def _remove_stale(self, prefix: str) -> None:
        """Remove the temp folders of ``root`` that no live writer owns (we hold its lock), except ours."""
        for p in sorted(self.root.parent.iterdir()):
            if not p.name.startswith(prefix) or p == self.path:
                continue
            m = re.fullmatch(r"(\d+)-[0-9a-f]{8}", p.name[len(prefix):])
            if m and int(m.group(1)) != os.getpid() and pid_exists(int(m.group(1))):
                continue  # a writer of a version without the lock may still be running
            shutil.rmtree(p, ignore_errors=True)
            self._warn(f"{p}: removed a partial dataset left by an interrupted run (another configuration or "
                       "another tipseg version)")

    def _finished_record(self, name: str) -> dict | None:
        try:
            rec = json.loads((self.path / self.FINISHED_DIR / f"{name}.json").read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != self.resume_key or not isinstance(rec.get("info"), dict):
            return None
        return rec["info"] if (self.path / name / COMPLETE_MARKER).is_file() else None

    def _sweep(self) -> dict[str, dict]:
        """Keep the finished procedures of the temp folder, remove everything else; returns their records."""
        kept = {}
        for p in sorted(self.path.iterdir()):
            if p.name == self.FINISHED_DIR:
                continue
            info = self._finished_record(p.name) if p.is_dir() and p.name != INSTRUMENTS_DIR else None
            if info is not None:
                kept[p.name] = info
            elif p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
        fin = self.path / self.FINISHED_DIR
        for f in sorted(fin.iterdir()) if fin.is_dir() else ():
            if f.name.removesuffix(".json") not in kept or not f.name.endswith(".json"):
                f.unlink()
        return kept

    def _resume(self) -> None:
        self._reused = self._sweep()
        if self._reused:
            self._warn(f"{self.root}: resuming an interrupted run: reusing {len(self._reused)} finished "
                       f"procedure(s) ({', '.join(self._reused)}) from {self.path.name}")

    def finished(self, name: str) -> dict | None:
        """The record of procedure ``name`` if an interrupted run finished it (reused as it is), else None."""
        return self._reused.get(name)

    def procedure_folder(self, name: str) -> Path:
        """The folder a (worker-process) :class:`ProcedureWriter` writes procedure ``name`` into."""
        if self.path is None:
            raise TipsegError("use DatasetWriter inside a `with` block", self.root)
        bad = check_name(name, "procedure")
        if bad or name == INSTRUMENTS_DIR:
            raise TipsegError(bad or f"procedure may not be named {INSTRUMENTS_DIR!r}", self.root)
        return self.path / name

    def procedure(self, name: str, camera_left: PinholeCamera, camera_right: PinholeCamera | None = None,
                  T_left_right: Pose | np.ndarray | None = None, image_only: bool = False,
                  kinematics_in_camera_frame: bool = False) -> ProcedureWriter:
        folder = self.procedure_folder(name)
        if name in self._writers or name in self._reused:
            raise TipsegError(f"procedure {name!r} is written twice" + (" (an interrupted run finished it; see "
                              "DatasetWriter.finished)" if name in self._reused else ""), self.root)
        pw = ProcedureWriter(folder, camera_left, camera_right, T_left_right, instrument_types=self.instruments,
                             image_only=image_only, kinematics_in_camera_frame=kinematics_in_camera_frame)
        self._writers[name] = pw
        return pw

    def finish_procedure(self, name: str, info: Mapping | None = None) -> None:
        """Close procedure ``name``'s writer; with a ``resume_key``, record it finished (atomically, after its
        files and completion marker) with ``info`` (plain JSON types), which :meth:`finished` returns to the
        next run."""
        if name not in self._writers:
            raise TipsegError(f"procedure {name!r} has no writer", self.root)
        self._writers[name].close()
        if self.resume_key is not None:
            (self.path / self.FINISHED_DIR).mkdir(exist_ok=True)
            write_json_atomic(self.path / self.FINISHED_DIR / f"{name}.json",
                              {"key": self.resume_key, "info": dict(info or {})})

    def add_instrument(self, instrument_type: str, folder: str | Path) -> None:
        """Copy a user CAD instrument folder (instrument.yaml + part meshes) into ``instruments/<type>``."""
        if self.path is None:
            raise TipsegError("use DatasetWriter inside a `with` block", self.root)
        bad = check_name(instrument_type, "instrument type")
        if bad:
            raise TipsegError(bad, folder)
        if not (Path(folder) / "instrument.yaml").is_file():
            raise TipsegError("no instrument.yaml in the instrument folder", folder)
        shutil.copytree(folder, self.path / INSTRUMENTS_DIR / instrument_type)
        self.instruments[instrument_type] = f"{INSTRUMENTS_DIR}/{instrument_type}"
        for pw in self._writers.values():
            if pw.instrument_types is not None:
                pw.instrument_types.add(instrument_type)

    def _finalise(self) -> None:
        for pw in self._writers.values():
            pw.close()
        names = []
        for d in sorted(p for p in self.path.iterdir()
                        if p.is_dir() and p.name != INSTRUMENTS_DIR and not p.name.startswith(".")):
            if not (d / COMPLETE_MARKER).is_file():
                raise TipsegError("procedure folder was not completed (its ProcedureWriter was never closed)", d)
            names.append(d.name)
        if not names:
            raise TipsegError("no procedures were written", self.root)
        for n in names:  # every procedure must read back (those reused from an interrupted run included)
            proc = read_procedure(n, self.path / n, self.path, tuple(self.instruments))
            if proc.has_kinematics:  # (its camera.yaml's static camera included)
                proc.kinematics  # noqa: B018
        for n in names:
            (self.path / n / COMPLETE_MARKER).unlink()
        shutil.rmtree(self.path / self.FINISHED_DIR, ignore_errors=True)
        doc = {"procedures": names, "instruments": self.instruments}
        if self.meta:
            doc["meta"] = self.meta
        text = yaml.safe_dump({"name": self.name}) + f"parts: [{', '.join(PARTS)}]\n"
        (self.path / DATASET_YAML).write_text(text + yaml.safe_dump(doc, sort_keys=False))
        self._check_target()
        old = None
        if self.root.exists():
            old = self.root.parent / f".{self.root.name}.old-{uuid.uuid4().hex[:8]}"
            self.root.rename(old)
        try:
            self.path.rename(self.root)
        except OSError:
            if old is not None:
                old.rename(self.root)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def _keep_finished(self) -> bool:
        """After a failure: keep the finished procedures for the next run (True if there are any)."""
        if self.resume_key is None:
            return False
        kept = self._sweep()
        if kept:
            self._warn(f"{self.root}: stopped; kept {len(kept)} finished procedure(s) ({', '.join(kept)}) in "
                       f"{self.path}: the same command reuses them (remove that folder to start over)")
        return bool(kept)

    def __exit__(self, exc_type, exc, tb) -> bool:
        ok = False
        try:
            if exc_type is None:
                self._finalise()
                ok = True
        finally:
            try:
                if self.path is not None and self.path.exists() and (ok or not self._keep_finished()):
                    shutil.rmtree(self.path, ignore_errors=True)
            finally:
                self.path = None
                if self._lock is not None:
                    self._lock.release()
                    self._lock = None
        return False
