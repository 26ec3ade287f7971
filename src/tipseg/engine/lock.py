"""A lock file that says which process holds a piece of work, and that survives reused PIDs and shared disks.

The lock holds JSON: the holder's pid, hostname, boot id, process start time and the lock's creation
time. It is created whole (written to a temporary file, then hard-linked to its name, which fails if
the name exists). Another process on the same host decides whether the holder is still there:

- same boot, pid alive and the same process start time: held (respected);
- pid gone, another start time (the pid was reused) or another boot of the machine: stale, taken over
  with a message;
- another host (a shared file system): respected, since its processes cannot be seen from here.

Used by ``tipseg cv`` (one lock per fold) so several processes can share one ``--out``.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from tipseg.atomic import temporary_name
from tipseg.errors import TipsegError

#: an unparseable lock (an old pid-only lock is parsed) this old is stale; younger, it may be being written
UNREADABLE_STALE_S = 60.0


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip() or None
    except OSError:
        return None


def _proc_start(pid: int) -> str | None:
    """Field 22 of ``/proc/<pid>/stat`` (start time in clock ticks since boot), or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rfind(")") + 2:].split()  # the command name (field 2) may hold spaces
    return fields[19] if len(fields) > 19 else None  # fields[0] is field 3


def process_start_time(pid: int, source: str | None = None) -> tuple[str | None, str | None]:
    """(start time, source) of process ``pid``: psutil's create_time if installed, else /proc; (None, None)
    if unknown. ``source`` asks for one source (``"psutil"`` or ``"proc"``), as recorded in a lock."""
    if source in (None, "psutil"):
        try:
            import psutil

            return repr(psutil.Process(pid).create_time()), "psutil"
        except ImportError:
            pass
        except Exception:  # noqa: BLE001 (NoSuchProcess, AccessDenied, ZombieProcess)
            return None, "psutil"
    if source in (None, "proc"):
        value = _proc_start(pid)
        return value, "proc" if value is not None else None
    return None, None


def _alive(pid: int) -> bool:
    """A process with this pid exists and is not a zombie (one that ended but was not reaped yet)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, another user's
    except OSError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat[stat.rfind(")") + 2:].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True


def this_process() -> dict:
    start, source = process_start_time(os.getpid())
    return {"pid": os.getpid(), "hostname": socket.gethostname(), "boot_id": _boot_id(), "start_time": start,
            "start_time_source": source, "created_utc": datetime.now(UTC).isoformat(timespec="seconds")}


@dataclass
class Holder:
    """Who holds a lock, as read from it, and what this process concluded."""

    record: dict
    state: str  #: "ours", "live" (this host), "remote" (another host), "stale", "unreadable"
    why: str = ""

    def describe(self) -> str:
        r = self.record
        host = r.get("hostname") or "this host"
        since = f" since {r['created_utc']}" if r.get("created_utc") else ""
        return f"pid {r.get('pid', '?')} on {host}{since}"


def read_holder(path: Path) -> Holder | None:
    """The holder of the lock at ``path`` (None if there is no lock), judged from this process."""
    try:
        text = path.read_text()
        mtime = path.stat().st_mtime
    except FileNotFoundError:
        return None
    except OSError as e:
        raise TipsegError(f"cannot read the lock ({e.strerror or e})", path) from e
    try:
        rec = json.loads(text)
    except ValueError:
        rec = None
    if isinstance(rec, int):  # a lock of an older tipseg: only a pid
        rec = {"pid": rec}
    if not isinstance(rec, dict) or not isinstance(rec.get("pid"), int):
        old = time.time() - mtime > UNREADABLE_STALE_S
        return Holder({}, "stale" if old else "unreadable", "an unreadable lock" + (f" {time.time() - mtime:.0f} s old"
                                                                                     if old else ""))
    me = this_process()
    host = rec.get("hostname")
    if host is not None and host != me["hostname"]:
        return Holder(rec, "remote", f"held by a process on another host ({host}), which cannot be checked from here")
    if rec.get("boot_id") and me["boot_id"] and rec["boot_id"] != me["boot_id"]:
        return Holder(rec, "stale", "written before this machine last booted")
    pid = rec["pid"]
    if not _alive(pid):
        return Holder(rec, "stale", f"its process (pid {pid}) is gone")
    if rec.get("start_time") is not None:
        now, _ = process_start_time(pid, rec.get("start_time_source"))
        if now is not None and now != rec["start_time"]:
            return Holder(rec, "stale", f"pid {pid} is now another process (started at another time)")
    else:  # an older lock without a start time: a process started after the lock was written is not its holder
        started = _started_epoch(pid)
        if started is not None and started > mtime + 1.0:
            return Holder(rec, "stale", f"pid {pid} is now another process (started after the lock was written)")
    if pid == me["pid"] and rec.get("start_time") == me["start_time"]:
        return Holder(rec, "ours")
    return Holder(rec, "live", f"held by pid {pid} on this host, still running")


def _started_epoch(pid: int) -> float | None:
    value, _ = process_start_time(pid, "psutil")
    if value is not None:
        return float(value)
    ticks = _proc_start(pid)
    try:
        btime = next(int(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                     if line.startswith("btime "))
        return btime + int(ticks) / os.sysconf("SC_CLK_TCK") if ticks is not None else None
    except (OSError, StopIteration, ValueError):
        return None


def _create(path: Path, record: dict) -> bool:
    """Create the lock whole; False if it exists."""
    data = (json.dumps(record) + "\n").encode()
    tmp = temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)  # atomic, fails if the name exists (also on NFS)
            return True
        except FileExistsError:
            return False
        except OSError:  # a file system without hard links: exclusive create
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return False
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            return True
    except OSError as e:
        raise TipsegError(f"cannot create the lock ({e.strerror or e})", path) from e
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def _take_over(path: Path, stale_text: str) -> None:
    """Remove the stale lock whose text is ``stale_text`` (a fresh lock that replaced it meanwhile is kept)."""
    grave = temporary_name(path.with_name(path.name + ".stale"))
    try:
        os.rename(path, grave)
    except FileNotFoundError:
        return  # someone else took it over first
    try:
        if grave.read_text() != stale_text:  # we moved another process's fresh lock: put it back
            with contextlib.suppress(FileExistsError):
                os.link(grave, path)
    finally:
        grave.unlink(missing_ok=True)


def acquire(path: Path, log=print) -> Holder | None:
    """Take the lock at ``path`` for this process: None when taken, else the Holder that keeps it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(5):
        if _create(path, this_process()):
            return None
        holder = read_holder(path)
        if holder is None:
            continue  # released meanwhile
        if holder.state == "ours":
            return None
        if holder.state != "stale":
            return holder
        try:
            text = path.read_text()
        except FileNotFoundError:
            continue
        log(f"[lock] {path}: taking over a stale lock ({holder.describe() if holder.record else 'no holder'}: "
            f"{holder.why})")
        _take_over(path, text)
    holder = read_holder(path)
    return holder if holder is not None and holder.state != "ours" else Holder({}, "unreadable", "contended")


def release(path: Path) -> None:
    """Remove the lock at ``path`` if this process holds it."""
    holder = read_holder(Path(path))
    if holder is not None and holder.state == "ours":
        Path(path).unlink(missing_ok=True)
