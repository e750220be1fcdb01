"""One writer per stage: a lock file ``runs/<run>/<stage>/_lock.json`` holding the writer's pid and host.

:func:`stage_lock` writes the file for the duration of a stage run and removes it afterwards; taking and
releasing happen under an ``flock`` on the stage folder (so two takers never both win). A second writer finds it and gets a :class:`StageLockedError` naming the holder. A lock
left by a writer that died (SIGKILL, power loss) is *stale*: on the same host its pid no longer runs (or now
belongs to a process started after the lock), and it is taken over with a warning. A lock from another host
cannot be checked from here; the message says which file to delete once that host's run is known to be gone.

A run on an object store keeps the same record as the object ``<stage>/_lock.json`` (:func:`store_lock`), created
with a conditional PUT where the store has one (S3 ``If-None-Match``) and deleted only by deletes conditional on the
version (ETag) the deleter owns or judged stale (S3 ``If-Match``); docs/scaling.md says what holds elsewhere.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
import time
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

if TYPE_CHECKING:
    from fte_pipeline.runner.storage import ObjectStore

LOCK_NAME = "_lock.json"
log = logging.getLogger("fte.runner")


class StageLockedError(RuntimeError):
    """Another live writer holds the stage's lock."""


def lock_path(stage_dir: Path) -> Path:
    return Path(stage_dir) / LOCK_NAME


def read_lock(stage_dir: Path) -> dict[str, Any] | None:
    """The holder record of ``stage_dir``'s lock, or None when unlocked (an unreadable record reads as {})."""
    try:
        return json.loads(lock_path(stage_dir).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


def _process_start(pid: int) -> float | None:
    """Start time of ``pid`` in seconds since the epoch (Linux ``/proc``: boot time + start ticks), or None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        boot = next(float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines() if line.startswith("btime"))
        return boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def holder_alive(holder: dict[str, Any]) -> bool:
    """Whether the lock's holder may still run: False only when it provably does not (same host, pid gone)."""
    if holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
        return bool(holder)  # another host (or an unreadable record): assume alive
    pid = int(holder["pid"])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    started = _process_start(pid)
    return started is None or started <= float(holder.get("time", started)) + 2.0  # a reused pid started later


def describe(holder: dict[str, Any], path: Path) -> str:
    return (
        f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')} since {holder.get('since', '?')} "
        f"({holder.get('command', '?')}); lock file {path}"
    )


@contextmanager
def _guard(stage_dir: Path) -> Iterator[None]:
    """Serialises lock taking and releasing among processes (``flock`` on the stage folder, freed if one dies)."""
    fd = os.open(stage_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the flock


def _record(command: str) -> dict[str, Any]:
    return {
        "pid": os.getpid(), "host": socket.gethostname(), "time": time.time(),
        "since": datetime.now(timezone.utc).isoformat(timespec="seconds"), "command": command,
    }


def _parse_record(data: bytes) -> dict[str, Any]:
    try:
        return json.loads(data)
    except ValueError:
        return {}


def read_store_lock(store: ObjectStore, stage: str) -> dict[str, Any] | None:
    """The holder record of ``stage``'s lock object, or None when unlocked (an unreadable record reads as {})."""
    data = store.read_bytes(f"{stage}/{LOCK_NAME}")
    return None if data is None else _parse_record(data)


@contextmanager
def store_lock(store: ObjectStore, stage: str, command: str) -> Iterator[str]:
    """:func:`stage_lock` for a run on an object store: the lock is the object ``<stage>/_lock.json``.

    Taken with a conditional create; a stale holder's lock is removed with a delete conditional on the version
    that was judged stale (so of two runs taking over one stale lock, one wins and the other finds a live
    holder), and released with a delete conditional on this run's own version: a run whose lock was taken over
    while it was presumed dead never deletes the new holder's lock (:meth:`ObjectStore.delete_if_match`).
    """
    rel = f"{stage}/{LOCK_NAME}"
    data = (json.dumps(_record(command), sort_keys=True) + "\n").encode()
    tag = store.create_exclusive(rel, data)
    if tag is None:
        found = store.read_tagged(rel)
        holder = None if found is None else _parse_record(found[0])
        if holder is not None and holder_alive(holder):
            raise StageLockedError(
                f"{store.uri}/{stage} is being written by another run: {describe(holder, Path(rel))}; wait for it to "
                f"finish, or delete the lock object {store.uri}/{rel} if that process is gone"
            )
        if found is not None:
            log.warning("taking over the stale lock of %s", describe(holder or {}, Path(f"{store.uri}/{rel}")))
            store.delete_if_match(rel, found[1])
        tag = store.create_exclusive(rel, data)
        if tag is None:
            raise StageLockedError(f"{store.uri}/{rel}: another run took the lock at the same moment; try again")
    try:
        yield rel
    finally:
        if not store.delete_if_match(rel, tag):
            log.warning("%s/%s: the lock was taken over by another run while this one held it; left to that run",
                        store.uri, rel)


@contextmanager
def stage_lock(stage_dir: Path, command: str) -> Iterator[Path]:
    """Holds ``stage_dir``'s lock while the block runs; raises StageLockedError if a live writer holds it."""
    path = lock_path(stage_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = _record(command)
    with _guard(stage_dir):
        holder = read_lock(stage_dir)
        if holder is not None:
            if holder_alive(holder):
                raise StageLockedError(
                    f"{stage_dir} is being written by another run: {describe(holder, path)}; wait for it to finish, "
                    "or delete the lock file if that process is gone"
                )
            log.warning("taking over the stale lock of %s", describe(holder, path))
        path.write_text(json.dumps(record, sort_keys=True) + "\n")
    try:
        yield path
    finally:
        with _guard(stage_dir):
            if read_lock(stage_dir) == record:
                path.unlink(missing_ok=True)
