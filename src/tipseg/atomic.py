"""Result files written whole or not at all, and append-only JSON-lines logs that survive a kill.

Every ``write_*_atomic`` writes to a temporary file in the destination's own folder (a unique name:
``.<name>.tmp-<pid>-<random>``, so two processes writing the same file never share one), flushes and
fsyncs it, then renames it over the destination with :func:`os.replace`. A reader sees the old file or
the new one, never half of one; a write that fails leaves the old file as it was and raises
:class:`~tipseg.errors.TipsegError` naming the file.

:func:`append_jsonl` appends one record per line and fsyncs it; a last line torn by a kill (no
newline at the end) is repaired before the next append, with a warning. :func:`read_jsonl` reads such
a log and ignores a torn last line, with a warning.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from tipseg.errors import TipsegError

Warn = Callable[[str], None]


def _warn_default(message: str) -> None:
    warnings.warn(message, stacklevel=3)


def temporary_name(path: str | Path) -> Path:
    """A fresh temporary path beside ``path`` (same folder, so the rename stays on one file system)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", encoding: str | None = "utf-8",
                newline: str | None = None) -> Iterator[IO[Any]]:
    """Open a temporary file for writing; on a clean exit it replaces ``path``, on an exception it is removed.

    ``mode`` is ``"w"`` (text) or ``"wb"`` (bytes). The folder of ``path`` must exist.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', not {mode!r}")
    path = Path(path)
    tmp = temporary_name(path)
    kwargs = {} if mode == "wb" else {"encoding": encoding, "newline": newline}
    try:
        f = open(tmp, mode, **kwargs)  # noqa: SIM115 (closed below, before the rename)
    except OSError as e:
        raise TipsegError(f"cannot write ({e.strerror or e})", where=path) from e
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise TipsegError(f"cannot write ({e.strerror or e})", where=path) from e
        raise
    _fsync_folder(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns ``path``."""
    return write_bytes_atomic(path, text.encode(encoding))


def write_json_atomic(path: str | Path, obj: Any, indent: int | None = 2, sort_keys: bool = False,
                      default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``obj`` as JSON (``json.dumps(obj, indent=...)`` and a newline) atomically; returns ``path``."""
    try:
        text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default)
    except (TypeError, ValueError) as e:
        raise TipsegError(f"cannot write JSON ({e})", where=path) from e
    return write_text_atomic(path, text + "\n")


def write_png_atomic(path: str | Path, image: Any, params: list[int] | None = None) -> Path:
    """Encode ``image`` (an OpenCV BGR array or a PIL image) by the suffix of ``path``; write it atomically.

    An image OpenCV cannot encode raises :class:`TipsegError` (``cv2.imwrite`` would only return False).
    """
    path = Path(path)
    suffix = path.suffix.lower() or ".png"
    if hasattr(image, "save") and not hasattr(image, "shape"):  # a PIL image
        import io

        buf = io.BytesIO()
        fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(suffix, "PNG")
        try:
            image.save(buf, format=fmt)
        except (OSError, ValueError) as e:
            raise TipsegError(f"cannot encode image ({e})", where=path) from e
        return write_bytes_atomic(path, buf.getvalue())
    import cv2

    try:
        ok, encoded = cv2.imencode(suffix, image, params or [])
    except cv2.error as e:
        raise TipsegError(f"cannot encode image ({str(e).strip().splitlines()[-1]})", where=path) from e
    if not ok:
        raise TipsegError("cannot encode image", where=path)
    return write_bytes_atomic(path, encoded.tobytes())


def _last_newline(f: IO[bytes], size: int) -> int:
    """The offset just after the last ``\\n`` of an open binary file of ``size`` bytes (0 if none)."""
    pos = size
    while pos > 0:
        step = min(65536, pos)
        f.seek(pos - step)
        chunk = f.read(step)
        i = chunk.rfind(b"\n")
        if i >= 0:
            return pos - step + i + 1
        pos -= step
    return 0


def repair_jsonl(path: str | Path, warn: Warn | None = None) -> bool:
    """Make the log at ``path`` end on a whole line: a torn last line is cut off (with a warning).

    A last line that lacks only its newline but parses is kept (the newline is added). Returns True
    when the file was changed. A missing file is left alone.
    """
    path = Path(path)
    warn = warn or _warn_default
    try:
        f = open(path, "r+b")  # noqa: SIM115
    except FileNotFoundError:
        return False
    except OSError as e:
        raise TipsegError(f"cannot open ({e.strerror or e})", where=path) from e
    with f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return False
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return False
        cut = _last_newline(f, size)
        f.seek(cut)
        tail = f.read()
        try:
            json.loads(tail.decode("utf-8"))
            whole = True
        except (UnicodeDecodeError, ValueError):
            whole = False
        if whole:
            f.seek(0, os.SEEK_END)
            f.write(b"\n")
        else:
            warn(f"{path}: dropped a torn last line ({size - cut} bytes, left by an interrupted write)")
            f.truncate(cut)
        f.flush()
        os.fsync(f.fileno())
    return True


def append_jsonl(path: str | Path, record: Any, warn: Warn | None = None) -> None:
    """Append ``record`` as one JSON line to ``path`` (created if missing) and fsync it.

    A torn last line left by an earlier kill is repaired first (see :func:`repair_jsonl`).
    """
    path = Path(path)
    try:
        line = json.dumps(record, separators=(", ", ": "))
    except (TypeError, ValueError) as e:
        raise TipsegError(f"cannot write JSON ({e})", where=path) from e
    repair_jsonl(path, warn)
    try:
        with open(path, "ab") as f:
            f.write(line.encode("utf-8") + b"\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise TipsegError(f"cannot write ({e.strerror or e})", where=path) from e


def read_jsonl(path: str | Path, warn: Warn | None = None) -> list[Any]:
    """The records of a JSON-lines log; a torn last line is ignored (a warning), any other bad line raises."""
    path = Path(path)
    warn = warn or _warn_default
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TipsegError(f"cannot read ({e.strerror or e})", where=path) from e
    lines = data.split(b"\n")
    torn_possible = not data.endswith(b"\n")
    records = []
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            records.append(json.loads(raw.decode("utf-8")))
        except (UnicodeDecodeError, ValueError) as e:
            if torn_possible and i == len(lines) - 1:
                warn(f"{path}: ignored a torn last line ({len(raw)} bytes, left by an interrupted write)")
                break
            raise TipsegError(f"line {i + 1} is not JSON ({e})", where=path) from e
    return records
