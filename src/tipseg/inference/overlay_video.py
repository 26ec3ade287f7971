"""``overlay.mp4`` of ``tipseg predict``, written while the frames are segmented.

Each overlay goes to ffmpeg as it is drawn (never read back from its JPEG); only frames segmented by an
earlier, interrupted run are read from their JPEG. The file appears whole or not at all: ffmpeg writes a
temporary file beside it, renamed into place by :meth:`OverlayVideo.close`; an error or interruption
removes it.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Self

import cv2
import numpy as np

from tipseg.atomic import temporary_name


def frame_rate(timestamps) -> float:
    """The median frame rate of ``timestamps`` (seconds), 1 fps when unknown."""
    dt = np.diff(np.asarray(list(timestamps), float))
    return float(1.0 / np.median(dt)) if len(dt) and np.median(dt) > 0 else 1.0


class OverlayVideo:
    """``with OverlayVideo(path, fps) as v: v.add(bgr) ...; v.close()``: an MP4 of BGR frames of one size (the
    first frame's; a frame of another size is left out)."""

    def __init__(self, path: str | Path, fps: float):
        self.path = Path(path)
        self.fps = max(float(fps), 0.1)
        self._tmp = self.path.with_name(temporary_name(self.path).name + ".mp4")  # ffmpeg picks the container by suffix
        self._writer = None
        self._hw: tuple[int, int] | None = None
        self.frames = 0

    def add(self, bgr: np.ndarray) -> None:
        h, w = bgr.shape[:2]
        if self._writer is None:
            import imageio_ffmpeg

            self._hw = (h, w)
            self._writer = imageio_ffmpeg.write_frames(str(self._tmp), (w + w % 2, h + h % 2), fps=self.fps, quality=7,
                                                       macro_block_size=2, ffmpeg_log_level="error")
            self._writer.send(None)
        if (h, w) != self._hw:
            return
        img = np.pad(bgr[..., ::-1], ((0, h % 2), (0, w % 2), (0, 0)))  # ffmpeg takes RGB, even sizes
        self._writer.send(np.ascontiguousarray(img).tobytes())
        self.frames += 1

    def add_file(self, jpg: Path) -> None:
        """A frame drawn by an earlier run (its overlay JPEG); a missing or unreadable file is left out."""
        img = cv2.imread(str(jpg))
        if img is not None:
            self.add(img)

    def close(self) -> Path | None:
        """Finish the file and move it into place; None when no frame was added."""
        if self._writer is None:
            return None
        self._writer.close()
        self._writer = None
        os.replace(self._tmp, self.path)
        return self.path

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        if self._writer is not None:  # not closed: an error or an interruption
            with contextlib.suppress(Exception):  # ffmpeg may already be gone; the file is dropped either way
                self._writer.close()
        self._tmp.unlink(missing_ok=True)
