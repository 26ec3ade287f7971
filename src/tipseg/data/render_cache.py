"""The rendered part mask R of every frame, cached on disk per procedure and render settings.

R comes from the kinematics only (``tipseg.render``), never from the labels. Rendering a frame costs
tens of milliseconds, so training renders each frame once and keeps the label PNG under::

    <cache root>/render/<procedure>-<key>/<frame>.png      labels 0..3 at the camera's size

``key`` is a hash of everything R depends on: the render config, the instrument specs (and the bytes
of a user's CAD files), the procedure's camera.yaml, frames.csv and kinematics.csv, and the matching
tolerance. Change any of them and the key changes, so a stale R is never read; old folders are left
for ``rm -r`` (they are small). Files are written to a temporary name and renamed, so an interrupted
run leaves only whole files, and the next run renders only the missing ones. The cache root is
``<dataset>/.tipseg-cache`` unless one is given (a read-only dataset).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from tipseg.atomic import write_png_atomic
from tipseg.config import RenderConfig
from tipseg.data.fingerprint import hash_file, instruments_fingerprint
from tipseg.data.format import CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV, Dataset, Procedure
from tipseg.data.kinematics import DEFAULT_TOLERANCE_S
from tipseg.errors import TipsegError
from tipseg.instruments.cad import load_instrument
from tipseg.progress import track
from tipseg.render import KinematicsRenderer

CACHE_DIR_NAME = ".tipseg-cache"


def render_key(dataset: Dataset, procedure: Procedure, config: RenderConfig, tolerance_s: float,
               instruments_hash: str | None = None) -> str:
    """The cache key of one procedure's R (16 hex digits)."""
    h = hashlib.sha256(json.dumps({"render": config.model_dump(mode="json"), "tolerance_s": tolerance_s},
                                  sort_keys=True).encode())
    h.update((instruments_hash or instruments_fingerprint(dataset)).encode())
    for name in (CAMERA_YAML, FRAMES_CSV, KINEMATICS_CSV):
        hash_file(h, procedure.folder / name)
    if procedure.kinematics_digest is not None:  # calibrated kinematics (tipseg calibrate)
        h.update(f"calibration {procedure.kinematics_digest}".encode())
    return h.hexdigest()[:16]


class RenderCache:
    """``cache.labels(procedure, index)`` -> R (H, W) uint8, rendered on first use."""

    def __init__(self, dataset: Dataset, config: RenderConfig | None = None, root: str | Path | None = None,
                 tolerance_s: float = DEFAULT_TOLERANCE_S):
        self.dataset = dataset
        self.config = config or RenderConfig()
        self.root = Path(root) if root is not None else Path(dataset.root) / CACHE_DIR_NAME
        self.tolerance_s = tolerance_s
        self._instruments_hash = instruments_fingerprint(dataset)
        self._folders: dict[str, Path] = {}
        self._renderer = None
        self._instruments = None

    def folder(self, procedure: str) -> Path:
        if procedure not in self._folders:
            proc = self.dataset.procedures[procedure]
            key = render_key(self.dataset, proc, self.config, self.tolerance_s, self._instruments_hash)
            self._folders[procedure] = self.root / "render" / f"{procedure}-{key}"
        return self._folders[procedure]

    def path(self, procedure: str, index: int) -> Path:
        rec = self.dataset.procedures[procedure].record(index)
        return self.folder(procedure) / f"{rec.frame_id}.png"

    def _render(self, procedure: str, index: int, transform=None) -> np.ndarray:
        if self._renderer is None:
            self._renderer = KinematicsRenderer(self.config)
            self._instruments = {t: load_instrument(s, self.dataset.root) for t, s in self.dataset.instruments.items()}
        proc = self.dataset.procedures[procedure]  # the kinematics alone: no image is decoded to render R
        frame = proc.load_frame(index, self.tolerance_s, load_left=False, load_right=False, load_labels=False)
        kinematics = frame.kinematics if transform is None else transform(frame.kinematics)
        return self._renderer.render_frame(proc.camera_left, kinematics, self._instruments).labels

    def render_changed(self, procedure: str, index: int, transform) -> np.ndarray:
        """R of the frame's kinematics passed through ``transform(FrameKinematics) -> FrameKinematics``, rendered
        afresh and not cached (training's kinematics-error augmentation)."""
        return self._render(procedure, index, transform)

    def labels(self, procedure: str, index: int) -> np.ndarray:
        path = self.path(procedure, index)
        if path.is_file():
            r = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if r is not None:
                return r
        r = self._render(procedure, index)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_png_atomic(path, r)
        except (OSError, TipsegError) as err:  # write_png_atomic's TipsegError carries the OSError as its cause
            os_error = err if isinstance(err, OSError) else err.__cause__
            blocker = next((p for p in (self.root, *path.parents) if p.exists() and not p.is_dir()), None)
            if blocker is not None:
                why = f"{blocker} is a file, not a folder"
            elif isinstance(os_error, OSError):
                why = os_error.strerror or str(os_error)
            else:
                why = err.problem
            raise TipsegError(f"cannot write the render cache ({why}); remove it, or give another cache folder "
                              "(--cache-dir)", blocker or self.root) from None
        return r

    def fill(self, items: list[tuple[str, int]], progress: bool | None = None) -> int:
        """Render every ``(procedure, index)`` not cached yet; returns how many were rendered."""
        missing = [(p, i) for p, i in items if not self.path(p, i).is_file()]
        for p, i in track(missing, "rendering kinematics (cached)", enabled=progress):
            self.labels(p, i)
        return len(missing)
