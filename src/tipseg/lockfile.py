"""A lock file that says who holds it: pid, hostname and process start time.

:class:`OwnerLock` creates its file atomically with everything in it (written to a temporary file,
then hard-linked into place, which fails if the lock exists). A lock whose owner is gone is *stale*
and taken over with a warning: the owner is on this machine (same hostname) and either this machine
rebooted since (another boot id), no process has its pid, the process with its pid started at another
time (the pid was reused), or it has ended and waits to be reaped (a zombie). A lock of another
machine (a shared file system) is never taken over: its owner cannot be checked from here.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import uuid
import warnings
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Self

from tipseg.errors import TipsegError


def _boot_id() -> str | None:
    with contextlib.suppress(OSError):
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    return None


def _stat(pid: int) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first); [] if unknown or gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return []
    return stat[stat.rfind(")") + 2:].split()  # the command name may hold spaces and parentheses


def process_start(pid: int) -> str | None:
    """When process ``pid`` started (``<boot id>:<clock ticks since boot>``, Linux), None if unknown or gone."""
    fields = _stat(pid)
    return f"{_boot_id()}:{fields[19]}" if len(fields) > 19 else None


def pid_exists(pid: int) -> bool:
    """True if a process with id ``pid`` exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def owner_record() -> dict:
    """This process's entry for a lock file."""
    pid = os.getpid()
    return {"pid": pid, "hostname": socket.gethostname(), "process_start": process_start(pid),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds")}


def owner_is_gone(rec: dict) -> bool:
    """True when the owner of lock entry ``rec`` is known to be gone (see the module doc).

    An entry that is not one of ours (``{}``: empty or not JSON) is gone too: a lock file appears complete.
    """
    if not rec:
        return True
    if rec.get("hostname") != socket.gethostname():
        return False
    pid, start = rec.get("pid"), rec.get("process_start")
    if not isinstance(pid, int) or pid <= 0:
        return True
    if isinstance(start, str) and start.split(":")[0] not in ("None", _boot_id() or "None"):
        return True  # written before this machine's last reboot
    if not pid_exists(pid) or _stat(pid)[:1] in (["Z"], ["X"]):
        return True  # no such process, or one that ended and was not yet reaped by its parent
    now = process_start(pid)
    return start is not None and now is not None and now != start


def describe(rec: dict) -> str:
    host = rec.get("hostname", "?")
    when = f", started {rec['started_utc']}" if rec.get("started_utc") else ""
    return f"pid {rec.get('pid', '?')} on {host}{when}"


class OwnerLock:
    """``with OwnerLock(path, target):`` holds ``path`` for this process or raises :class:`TipsegError`.

    ``target``: what the lock protects, named in the error (e.g. the output folder). ``warn``: where the
    take-over of a stale lock is reported (default: :func:`warnings.warn`).
    """

    def __init__(self, path: str | Path, target: str | Path, warn: Callable[[str], None] | None = None):
        self.path = Path(path)
        self.target = str(target)
        self.record: dict | None = None
        self._warn = warn or (lambda m: warnings.warn(m, stacklevel=4))

    def _read(self, path: Path) -> dict | None:
        """The entry in ``path``; None if the file is gone; ``{}`` if it is not a lock entry."""
        try:
            text = path.read_text()
        except FileNotFoundError:
            return None
        except OSError as e:
            raise TipsegError(f"cannot read the lock file ({e.strerror or e})", path) from e
        try:
            rec = json.loads(text)
        except ValueError:
            return {}
        return rec if isinstance(rec, dict) else {}

    def acquire(self) -> None:
        rec = owner_record()
        tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            tmp.write_text(json.dumps(rec) + "\n")
        except OSError as e:
            raise TipsegError(f"cannot write the lock file ({e.strerror or e})", self.path) from e
        try:
            for _ in range(5):
                try:
                    os.link(tmp, self.path)  # atomic, and never replaces a lock that exists
                    self.record = rec
                    return
                except FileExistsError:
                    pass
                other = self._read(self.path)
                if other is None:
                    continue  # released meanwhile
                if not owner_is_gone(other):
                    raise TipsegError(f"another process is writing it ({describe(other)}; lock {self.path}); wait "
                                      "for it to finish, or remove the lock file if that process is gone",
                                      self.target)
                self._take_over(other)
            raise TipsegError(f"could not take the lock {self.path} (other processes keep taking it)", self.target)
        finally:
            tmp.unlink(missing_ok=True)

    def _take_over(self, stale: dict) -> None:
        """Remove the stale lock ``stale``, unless another process replaced it meanwhile (then leave theirs)."""
        moved = self.path.with_name(f"{self.path.name}.stale-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(self.path, moved)
        except FileNotFoundError:
            return
        if self._read(moved) != stale:  # we moved a fresh lock that was just made: put it back
            with contextlib.suppress(OSError):
                os.link(moved, self.path)
            moved.unlink(missing_ok=True)
            return
        moved.unlink(missing_ok=True)
        gone = describe(stale) if stale else "an unreadable entry"
        self._warn(f"{self.path}: took over a stale lock ({gone}: that process is gone)")

    def release(self) -> None:
        """Remove the lock file if it is still ours."""
        if self.record is not None and self._read(self.path) == self.record:
            self.path.unlink(missing_ok=True)
        self.record = None

    def __enter__(self) -> Self:
        self.acquire()
        return self

    def __exit__(self, *exc) -> bool:
        self.release()
        return False
