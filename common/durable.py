"""Files that survive a crash: written whole or not at all, and on the disk before the call returns."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
import time
from pathlib import Path


def write_durably(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably: a temporary file in the same folder, fsync it,
    rename it over ``path``, fsync the folder (so the rename itself survives a power cut). Raises OSError;
    the previous file is then untouched and no temporary file is left."""
    path = Path(path)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def move_aside(path: str | os.PathLike[str]) -> Path:
    """Rename a bad state file to ``<name>.rejected-<UTC time>`` (``-1``, ``-2``, … when that exists already),
    so that it is kept for inspection and never read again; the new path. Raises OSError."""
    path = Path(path)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    aside = path.with_name(f"{path.name}.rejected-{stamp}")
    n = 1
    while aside.exists():
        aside = path.with_name(f"{path.name}.rejected-{stamp}-{n}")
        n += 1
    os.replace(path, aside)
    return aside


def os_reason(exc: OSError) -> str:
    """What an OSError of a write means, in words (disk full, read-only file system, ...)."""
    return {errno.ENOSPC: "disk full", errno.EROFS: "read-only file system",
            errno.EACCES: "permission denied"}.get(exc.errno or 0, exc.strerror or str(exc))
