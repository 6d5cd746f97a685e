"""One writer per run folder: a lock file, created whole and only where none exists (a record
linked into place, or ``O_EXCL`` where the file system has no hard links), that names its holder (PID,
host, start time, command). A second run into a held folder stops at once naming the holder; the
lock of a process that died (a kill, a crash) is taken over, and said so."""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import json
import logging
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mtlfw.files import pid_alive

log = logging.getLogger("mtlfw.run_lock")

LOCK_NAME = ".mtlfw.lock"

#: folders this process holds (resolved path -> its lock record), so that the Hydra callback and
#: ``train`` share one lock
_HELD: dict[Path, dict[str, Any]] = {}


class RunFolderInUse(RuntimeError):
    """The run folder is held by another live process; the message names it."""


def _start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (Linux), to tell a reused PID apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name (field 2) may hold spaces and parentheses: count from the last ')'
    fields = stat[stat.rindex(")") + 2:].split()
    return int(fields[19])


def _record() -> dict[str, Any]:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start_ticks": _start_ticks(pid),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"), "command": " ".join(sys.argv)[:500]}


def read_holder(folder: str | Path) -> dict[str, Any] | None:
    """The lock record of ``folder``, or None when it is not locked (an unreadable or torn lock
    file, as a process killed while writing it leaves, reads as a dead holder's: ``{}``)."""
    path = Path(folder) / LOCK_NAME
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return {}
    try:
        rec = json.loads(text)
    except ValueError:
        return {}
    return rec if isinstance(rec, dict) else {}


def holder_alive(rec: dict[str, Any]) -> bool:
    """Whether the process a lock record names still runs. A holder on another host cannot be
    checked from here and counts as alive; a PID whose start time differs is a reused one."""
    try:
        pid = int(rec["pid"])
    except (KeyError, TypeError, ValueError):
        return False
    if rec.get("host") != socket.gethostname():
        return True
    if not pid_alive(pid):
        return False
    ticks = rec.get("start_ticks")
    return ticks is None or _start_ticks(pid) in (None, ticks)


def describe(rec: dict[str, Any]) -> str:
    return (f"pid {rec.get('pid')} on {rec.get('host')} since {rec.get('since')}"
            + (f" ({rec['command']})" if rec.get("command") else ""))


def _joins_parent_run(rec: dict[str, Any] | None) -> bool:
    """A helper process of the run that holds the lock: a DDP rank that Lightning started (its
    parent holds it), or a non-zero rank of a launcher (torchrun, SLURM), which writes nothing of
    its own into the folder."""
    if rec and rec.get("host") == socket.gethostname() and rec.get("pid") == os.getppid():
        return True
    for var in ("RANK", "SLURM_PROCID", "LOCAL_RANK", "NODE_RANK"):
        if os.environ.get(var, "0") not in ("", "0"):
            return True
    return False


def acquire(folder: str | Path) -> bool:
    """Lock ``folder`` for this process (creating it). Returns True when this call took the lock
    (the caller releases it), False when this process already holds it or joins its parent's
    run. Raises :class:`RunFolderInUse` naming the holder when another live process holds it."""
    folder = Path(folder).resolve()
    if folder in _HELD:
        return False
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    me = _record()
    # the record is written whole to a temporary file first and then linked into place (a link
    # fails where the lock exists, as O_EXCL does): a lock file is never seen empty or half
    # written, so no other taker mistakes a fresh lock for a dead holder's torn one
    tmp = folder / f".{LOCK_NAME}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(me, f)
        f.flush()
        os.fsync(f.fileno())
    try:
        for _ in range(3):
            try:
                _create(tmp, path, me)
            except FileExistsError:
                rec = read_holder(folder)
                if rec is None:
                    continue  # released meanwhile: try again
                if _joins_parent_run(rec):
                    return False
                if holder_alive(rec):
                    raise RunFolderInUse(
                        f"{folder} is in use by another run: {describe(rec)}. One run writes into a folder at a time: wait "
                        f"for it to end, or choose another hydra.run.dir (if that process is gone, delete {path})") from None
                _take_over(folder, rec)
                continue
            _HELD[folder] = me
            return True
    finally:
        tmp.unlink(missing_ok=True)
    raise RunFolderInUse(f"{folder}: could not take its lock {path} (it kept changing hands)")


def _create(tmp: Path, path: Path, me: dict[str, Any]) -> None:
    """Put the lock record at ``path``, failing with FileExistsError where a lock is: a hard link
    of the written ``tmp`` (atomic: never seen half written); on a file system without hard
    links, ``O_EXCL`` and a write."""
    try:
        os.link(tmp, path)
        return
    except FileExistsError:
        raise
    except OSError:  # no hard links here (some network or FUSE file systems)
        pass
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "w") as f:
        json.dump(me, f)
        f.flush()
        os.fsync(f.fileno())


def _take_over(folder: Path, rec: dict[str, Any]) -> None:
    """Remove the dead holder's lock file, serialised with any other process doing the same
    (an ``flock`` on a guard file), so that two takers never remove each other's fresh lock."""
    guard = folder / f"{LOCK_NAME}.guard"
    with open(guard, "a") as g:
        fcntl.flock(g, fcntl.LOCK_EX)
        try:
            now = read_holder(folder)
            if now is not None and now == rec:  # still the dead one's
                (folder / LOCK_NAME).unlink(missing_ok=True)
                log.warning("%s: took over the lock of a run that is no longer running (%s)", folder,
                            describe(rec) if rec else "an unreadable lock file")
        finally:
            fcntl.flock(g, fcntl.LOCK_UN)


def release(folder: str | Path) -> None:
    """Give up this process's lock of ``folder`` (the file is removed only if it is still ours)."""
    folder = Path(folder).resolve()
    me = _HELD.pop(folder, None)
    if me is None:
        return
    if read_holder(folder) == me:
        (folder / LOCK_NAME).unlink(missing_ok=True)


@contextlib.contextmanager
def locked(folder: str | Path) -> Iterator[None]:
    """``folder`` locked for the duration (a no-op where this process holds it already)."""
    took = acquire(folder)
    try:
        yield
    finally:
        if took:
            release(folder)


@atexit.register
def release_all() -> None:
    """Give up every lock this process holds (at exit, however it exits short of a kill)."""
    for folder in list(_HELD):
        release(folder)
