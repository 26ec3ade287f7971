"""Hashes of what a result depends on in a dataset, so that results of different data never mix.

:func:`dataset_fingerprint` (``tipseg cv``'s run ids and comparison keys) covers every procedure's
camera.yaml, frames.csv, kinematics.csv and LabelMe labels, and the instruments; :func:`instruments_fingerprint`
(also part of the render cache's key) covers the instrument specs and the bytes of a user's CAD files.
Images and masks are not hashed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tipseg.data.format import CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV, Dataset


def hash_file(h, path: Path) -> None:
    """Feed ``path``'s name and bytes (``<missing>`` when it is not a file) into the hash object ``h``."""
    h.update(path.name.encode())
    h.update(path.read_bytes() if path.is_file() else b"<missing>")


def instruments_fingerprint(dataset: Dataset) -> str:
    """Hash of the instrument specs and, for user CAD folders, every file in them."""
    h = hashlib.sha256(json.dumps(dataset.instruments, sort_keys=True).encode())
    for spec in sorted(dataset.instruments.values()):
        if not spec.startswith("builtin:"):
            folder = Path(dataset.root) / spec
            for f in sorted(folder.rglob("*")) if folder.is_dir() else ():
                if f.is_file():
                    hash_file(h, f)
    return h.hexdigest()


def generator_version(ds: Dataset) -> str | None:
    """The synthetic generator version that wrote ``ds`` (dataset.yaml ``meta.generator_version``), None for data
    not written by ``tipseg synth`` and for synthetic data written before versions were recorded."""
    version = ds.meta.get("generator_version")
    return None if version is None else str(version)


def dataset_identity(ds: Dataset) -> dict:
    """What every result records of the data it measured: the fingerprint and the generator version."""
    return {"dataset_fingerprint": dataset_fingerprint(ds), "generator_version": generator_version(ds)}


def dataset_fingerprint(ds: Dataset) -> str:
    """Hash of what a result depends on in a dataset: per procedure its cameras, frames, kinematics and labels."""
    h = hashlib.sha256(instruments_fingerprint(ds).encode())
    for name, proc in ds.procedures.items():
        h.update(name.encode())
        for f in (CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV):
            p = proc.folder / f
            h.update(p.read_bytes() if p.is_file() else b"")
        for rec in proc.frames:
            if rec.label is not None and rec.label.is_file():
                h.update(rec.label.read_bytes())
        if getattr(proc, "kinematics_digest", None) is not None:  # calibrated kinematics: other input
            h.update(f"calibration {proc.kinematics_digest}".encode())
    return h.hexdigest()[:16]
