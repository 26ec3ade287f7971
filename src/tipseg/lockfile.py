"""Lock files that say which process holds a piece of work, surviving reused pids, reboots and shared disks.

One implementation for every lock of tipseg: ``tipseg synth``'s output lock (:class:`OwnerLock`, taken by
:class:`~tipseg.data.writer.DatasetWriter`: refuses when busy) and ``tipseg cv``'s fold locks
(:func:`acquire` / :func:`release` at ``<fold>/.lock``: reports who holds a busy fold).

A lock holds one JSON object: the holder's pid, hostname, boot id, process start time (psutil's
create_time if installed, else field 22 of ``/proc/<pid>/stat``; the source is recorded) and the lock's
creation time. It is created whole: written to a temporary file beside it, fsynced, then hard-linked to
its name, which fails if the name exists (also on NFS); a file system without hard links is refused.
:func:`read_holder` says who holds a lock, judged from this process:

- ``remote``: another host (a shared file system); never taken over, its processes cannot be seen from here;
- ``stale``: this host, and the machine rebooted since (another boot id), no process has the pid, that
  process ended and waits to be reaped (a zombie), or the pid now names another process (another start
  time; for an old lock without one, a process started after the lock was written). An empty or
  unreadable lock is stale too: a lock appears whole, so it is never one being written;
- ``ours`` (this process) or ``live`` (another running process of this host).

:func:`acquire` takes a stale lock over race-free: take-overs are serialised by a guard file, whose holder
removes the lock only if it still is the one judged stale, so of several processes one wins.
Older locks are read too: a bare pid (``tipseg cv`` before this) and the first ``tipseg synth`` entry
(``process_start``: ``<boot id>:<clock ticks>``).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Self

from tipseg.errors import TipsegError


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def _stat(pid: int) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` from field 3 (the state) on; [] if unknown or gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return []
    return stat[stat.rfind(")") + 2:].split()  # the command name (field 2) may hold spaces and parentheses


def process_start_time(pid: int, source: str | None = None) -> tuple[str | None, str | None]:
    """(start time, source) of process ``pid``: psutil's create_time if installed, else /proc (clock ticks
    since boot); (None, None) if unknown. ``source`` asks for one source (``"psutil"`` or ``"proc"``), as
    recorded in a lock."""
    if source in (None, "psutil"):
        try:
            import psutil

            return repr(psutil.Process(pid).create_time()), "psutil"
        except ImportError:
            pass
        except Exception:  # noqa: BLE001 (NoSuchProcess, AccessDenied, ZombieProcess)
            return None, "psutil"
    if source in (None, "proc"):
        fields = _stat(pid)
        return (fields[19], "proc") if len(fields) > 19 else (None, None)
    return None, None


def pid_exists(pid: int) -> bool:
    """True if a process with id ``pid`` exists on this machine (a zombie included)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, another user's
    except OSError:
        return False
    return True


def _alive(pid: int) -> bool:
    """A process with this pid exists and is not a zombie (one that ended but was not reaped yet)."""
    return pid_exists(pid) and _stat(pid)[:1] not in (["Z"], ["X"])


def _started_epoch(pid: int) -> float | None:
    value, _ = process_start_time(pid, "psutil")
    if value is not None:
        return float(value)
    ticks, _ = process_start_time(pid, "proc")
    try:
        btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                     if line.startswith("btime "))
        return btime + int(ticks) / os.sysconf("SC_CLK_TCK") if ticks is not None else None
    except (OSError, StopIteration, ValueError):
        return None


def this_process() -> dict:
    """This process's entry for a lock file."""
    start, source = process_start_time(os.getpid())
    return {"pid": os.getpid(), "hostname": socket.gethostname(), "boot_id": _boot_id(), "start_time": start,
            "start_time_source": source, "created_utc": datetime.now(UTC).isoformat(timespec="seconds")}


@dataclass
class Holder:
    """Who holds a lock, as read from it, and what this process concluded."""

    record: dict  #: the lock's entry ({} if unreadable)
    state: str  #: "ours", "live" (this host), "remote" (another host), "stale", "contended" (from acquire)
    why: str = ""
    text: str = field(default="", repr=False)  #: the lock's text this was judged from

    def describe(self, since: str = " since") -> str:
        r = self.record
        when = f"{since} {r['created_utc']}" if r.get("created_utc") else ""
        return f"pid {r.get('pid', '?')} on {r.get('hostname') or 'this host'}{when}"


def _entry(text: str) -> dict:
    """The lock entry in ``text`` in today's form; {} if it is not one."""
    try:
        rec = json.loads(text)
    except ValueError:
        return {}
    if isinstance(rec, int) and not isinstance(rec, bool):  # tipseg cv before this: only a pid
        rec = {"pid": rec}
    if not isinstance(rec, dict) or not isinstance(rec.get("pid"), int) or isinstance(rec["pid"], bool):
        return {}
    if isinstance(rec.get("process_start"), str) and "start_time" not in rec:  # the first tipseg synth entry
        boot, _, ticks = rec.pop("process_start").rpartition(":")
        rec |= {"boot_id": None if boot in ("", "None") else boot, "start_time": ticks, "start_time_source": "proc"}
        rec.setdefault("created_utc", rec.pop("started_utc", None))
    return rec


def read_holder(path: str | Path) -> Holder | None:
    """Who holds the lock at ``path`` and whether it is stale (see the module doc); None if there is no lock."""
    path = Path(path)
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            text, mtime = f.read(), os.fstat(f.fileno()).st_mtime
    except FileNotFoundError:
        return None
    except OSError as e:
        raise TipsegError(f"cannot read the lock file ({e.strerror or e})", path) from e
    rec = _entry(text)
    if not rec:
        return Holder({}, "stale", "an unreadable lock", text)
    me = this_process()
    host, pid = rec.get("hostname"), rec["pid"]
    if host is not None and host != me["hostname"]:
        return Holder(rec, "remote", f"held by a process on another host ({host}), which cannot be checked from here",
                      text)
    if rec.get("boot_id") and me["boot_id"] and rec["boot_id"] != me["boot_id"]:
        return Holder(rec, "stale", "written before this machine last booted", text)
    if not _alive(pid):
        return Holder(rec, "stale", f"its process (pid {pid}) is gone", text)
    if rec.get("start_time") is not None:
        now, _ = process_start_time(pid, rec.get("start_time_source"))
        if now is not None and now != rec["start_time"]:
            return Holder(rec, "stale", f"pid {pid} is now another process (started at another time)", text)
    else:  # an old lock without a start time: a process started after the lock was written is not its holder
        started = _started_epoch(pid)
        if started is not None and started > mtime + 1.0:
            return Holder(rec, "stale", f"pid {pid} is now another process (started after the lock was written)",
                          text)
    if pid == me["pid"] and rec.get("start_time") == me["start_time"]:
        return Holder(rec, "ours", "held by this process", text)
    return Holder(rec, "live", f"held by pid {pid} on this host, still running", text)


def _create(path: Path, record: dict) -> bool:
    """Create the lock whole; False if it exists."""
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.link(tmp, path)  # atomic, and never replaces a lock that exists
        return True
    except FileExistsError:
        return False
    except OSError as e:
        raise TipsegError(f"cannot write the lock file ({e.strerror or e}; it needs a folder that allows hard "
                          "links)", path) from e
    finally:
        tmp.unlink(missing_ok=True)


#: a take-over guard older than this was left by a process that died within its few microseconds of take-over
_GUARD_STALE_S = 10.0


def _take_over(path: Path, stale: Holder) -> bool:
    """Remove the lock judged ``stale``; False if it was gone or replaced meanwhile, or another process is taking
    it over right now.

    Take-overs are serialised by a guard file beside the lock (created whole, as the lock is): only its holder
    reads the lock again and removes it if it is still the stale one. A fresh lock is never moved, so no process
    can create a lock in a moment when the name is empty by mistake (the earlier rename-aside-and-put-back left
    such a moment: two of six racing processes won, once, under load)."""
    guard = path.with_name(f"{path.name}.takeover")
    if not _create(guard, {"pid": os.getpid()}):
        with contextlib.suppress(OSError):
            if time.time() - guard.stat().st_mtime > _GUARD_STALE_S:
                guard.unlink()
        time.sleep(0.01)  # let the holder finish
        return False
    try:
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return False  # taken over and released already
        if text != stale.text:
            return False  # a fresh lock
        path.unlink()
        return True
    finally:
        guard.unlink(missing_ok=True)


def acquire(path: str | Path, on_take_over: Callable[[Holder], None] | None = None,
            reentrant: bool = False) -> Holder | None:
    """Take the lock at ``path`` (its folder must exist): None when this process holds it now, else the
    :class:`Holder` that keeps it (``live``, ``remote``, ``ours``, or ``contended`` when other processes keep
    taking it). A stale lock is taken over, and ``on_take_over(stale holder)`` told. ``reentrant``: a lock this
    process holds already counts as taken (None)."""
    path, record = Path(path), this_process()
    for _ in range(20):
        if _create(path, record):
            return None
        holder = read_holder(path)
        if holder is None:
            continue  # released meanwhile
        if holder.state == "ours" and reentrant:
            return None
        if holder.state != "stale":
            return holder
        if _take_over(path, holder) and on_take_over is not None:
            on_take_over(holder)
    holder = read_holder(path)
    if holder is not None and holder.state in ("live", "remote"):
        return holder
    return Holder({}, "contended", "other processes keep taking it")


def release(path: str | Path, record: dict | None = None) -> None:
    """Remove the lock at ``path`` if this process holds it (and its entry is ``record``, when given)."""
    holder = read_holder(path)
    if holder is not None and holder.state == "ours" and record in (None, holder.record):
        Path(path).unlink(missing_ok=True)


class OwnerLock:
    """``with OwnerLock(path, target):`` holds ``path`` for this process or raises :class:`TipsegError`
    (a live holder of this host, this process included, or a lock of another host).

    ``target``: what the lock protects, named in the error (e.g. the output folder). ``warn``: where the
    take-over of a stale lock is reported (default: :func:`warnings.warn`).
    """

    def __init__(self, path: str | Path, target: str | Path, warn: Callable[[str], None] | None = None):
        self.path = Path(path)
        self.target = str(target)
        self.record: dict | None = None
        self._warn = warn or (lambda m: warnings.warn(m, stacklevel=4))

    def acquire(self) -> None:
        def told(stale: Holder) -> None:
            gone = stale.describe(", started") if stale.record else "an unreadable entry"
            self._warn(f"{self.path}: took over a stale lock ({gone}: that process is gone)")

        holder = acquire(self.path, told)
        if holder is None:
            mine = read_holder(self.path)  # the entry just written (released, it is not ours to remove)
            self.record = mine.record if mine is not None and mine.state == "ours" else None
        elif holder.state == "contended":
            raise TipsegError(f"could not take the lock {self.path} (other processes keep taking it)", self.target)
        else:
            raise TipsegError(f"another process is writing it ({holder.describe(', started')}; lock {self.path}); "
                              "wait for it to finish, or remove the lock file if that process is gone", self.target)

    def release(self) -> None:
        """Remove the lock file if it is still ours."""
        if self.record is not None:
            release(self.path, self.record)
        self.record = None

    def __enter__(self) -> Self:
        self.acquire()
        return self

    def __exit__(self, *exc) -> bool:
        self.release()
        return False
