"""Atomic file writes: write to a temporary name in the same folder, fsync, then rename.

Files get the mode of a plain ``open`` (``0o666 & ~umask``), not the owner-only mode of ``mkstemp``.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

#: Row-group size for Parquet shards: readers stream one group at a time.
ROW_GROUP_SIZE = 64


def current_umask() -> int:
    """The process umask (from ``/proc/self/status`` where available; else set-and-restore)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _tmp_path(path: Path) -> Path:
    """A new empty temporary file beside ``path``, with the mode a plain ``open`` would give (0o666 & ~umask)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp creates 0o600; outputs follow the umask like any file
    finally:
        os.close(fd)
    return Path(tmp)


def _commit(tmp: Path, path: Path) -> None:
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        tmp.write_bytes(data)
        _commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_write_parquet(path: str | Path, table: pa.Table, row_group_size: int = ROW_GROUP_SIZE) -> Path:
    """Writes ``table`` as Parquet atomically; identical tables give byte-identical files."""
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        pq.write_table(table, tmp, row_group_size=row_group_size, compression="zstd", write_statistics=False)
        _commit(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tree_sha256(path: str | Path) -> str:
    """Content hash of a file, or of every file below a folder (names and bytes, sorted)."""
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        h.update(file_sha256(f).encode())
    return h.hexdigest()


#: ``renameat2`` flag: exchange two paths atomically (Linux >= 3.15; ext4, xfs, btrfs, tmpfs, overlayfs).
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swaps the paths ``a`` and ``b`` (both exist); False where the platform cannot."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    errno = ctypes.get_errno()
    if errno in (22, 38, 95):  # EINVAL / ENOSYS / EOPNOTSUPP: this file system or kernel cannot exchange
        return False
    raise OSError(errno, os.strerror(errno), str(a))


def replace_dir(new: str | Path, target: str | Path, carry: tuple[str, ...] = ()) -> Path:
    """Puts the fully built folder ``new`` at ``target`` in one step; the old ``target`` is deleted.

    The files named in ``carry`` (e.g. the stage's manifest and lock) are first copied from ``target`` into
    ``new`` so that they survive the swap. With ``renameat2(RENAME_EXCHANGE)`` a reader sees the old or the
    new folder, never a mix; where that is unavailable the old folder is renamed aside and the new one
    renamed in (for an instant ``target`` is missing, still never mixed). ``new`` must be on the same file
    system as ``target``; the old contents end up at ``new`` and are removed.
    """
    import shutil

    new, target = Path(new), Path(target)
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(new, target)
        return target
    for name in carry:
        if (target / name).is_file():
            shutil.copy2(target / name, new / name)
    if not _exchange(new, target):
        aside = target.with_name(f".{target.name}.old")
        shutil.rmtree(aside, ignore_errors=True)
        os.replace(target, aside)
        os.replace(new, target)
        new = aside
    shutil.rmtree(new, ignore_errors=True)
    return target
