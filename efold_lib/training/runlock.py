"""One trainer per run folder: a lock file that says which process is training a run.

Two processes that resume the same run would each write its checkpoint, curve and replay buffer, and the run's
lineage would be lost. :func:`run_lock` holds ``<run>/RUNNING`` for as long as :func:`efold_lib.train.train` works
in the folder. The file records the process (PID, host, the process's start time from ``/proc``, when the lock was
taken), so a lock left by a process that died (killed, the machine restarted) is recognised as stale and taken over,
and a PID that the system has since given to another process does not count as the trainer. A live holder makes a
second trainer stop before it touches anything, with :class:`RunLockedError`.

:func:`lock_holder` answers "is this run being trained right now?" (``python -m efold_lib runs`` uses it).

A limit: the lock is a record checked by PID, not a kernel lock. Two trainers started in the same instant on a
folder whose lock is *stale* could both take it over (with no lock file there, the exclusive create lets only one
in). ``fcntl.flock`` would close that gap, at the cost of telling a live holder apart only from inside its host.
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

LOCK = "RUNNING"
"""The lock file's name inside a run folder."""


class RunLockedError(RuntimeError):
    """Another live process is training this run folder."""


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (``/proc/PID/stat`` field 22), or ``None`` if unknown."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[-1].split()  # the command name (field 2) may hold spaces and brackets
    return fields[19] if len(fields) > 19 else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def _this_process() -> dict[str, Any]:
    pid = os.getpid()
    return {
        "pid": pid,
        "host": socket.gethostname(),
        "process_start": _start_time(pid),
        "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def read_lock(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The lock file's record (``None`` when there is none or it is unreadable)."""
    try:
        data = json.loads((Path(run_dir) / LOCK).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("pid"), int) else None


def lock_holder(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The record of the live process that holds the run's lock, or ``None`` (no lock, or a stale one).

    A lock from another host counts as live: this machine cannot tell, and a shared folder must not get two
    trainers."""
    rec = read_lock(run_dir)
    if rec is None:
        return None
    if rec.get("host") != socket.gethostname():
        return rec
    pid = int(rec["pid"])
    if not _alive(pid):
        return None
    started = rec.get("process_start")
    if started is not None and _start_time(pid) not in (None, started):  # the PID now belongs to another process
        return None
    return rec


@contextmanager
def run_lock(run_dir: str | os.PathLike[str]) -> Iterator[dict[str, Any]]:
    """Hold ``run_dir``'s lock for the ``with`` block (re-entrant within one process); raises
    :class:`RunLockedError` when another live process holds it. A stale lock is taken over."""
    path = Path(run_dir) / LOCK
    holder = lock_holder(run_dir)
    me = _this_process()
    if holder is not None and (holder.get("pid"), holder.get("host")) == (me["pid"], me["host"]):
        yield holder  # this process holds it already (a recipe's stages, one after another)
        return
    if holder is not None:
        raise RunLockedError(
            f"{run_dir} is being trained by process {holder['pid']} on {holder.get('host')} since "
            f"{holder.get('since')}; touch {Path(run_dir) / 'STOP'} to stop it after its epoch"
            + (f" (if that process is gone, delete {path})" if holder.get("host") != me["host"] else "")
        )
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)  # stale
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:  # another trainer took it between the check and now
        rec = read_lock(run_dir) or {}
        raise RunLockedError(f"{run_dir} was just locked by process {rec.get('pid')}") from None
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(me, f)
    try:
        yield me
    finally:
        rec = read_lock(run_dir)
        if rec is not None and rec.get("pid") == me["pid"]:
            path.unlink(missing_ok=True)
