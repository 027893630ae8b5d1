"""Atomic file writes: a reader sees the old file or the new one, never a part."""

from __future__ import annotations

import os
import threading
from pathlib import Path

__all__ = ["atomic_write_text", "fsync_path"]


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically: temporary file, fsync, ``os.replace``, fsync dir."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent, directory=True)


def fsync_path(path: str | Path, *, directory: bool = False) -> None:
    """fsync a file, or (``directory``) a directory's entry list after a rename; a platform or
    filesystem that refuses it for directories is skipped, for a file the error is raised."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on directories
        if not directory:
            raise
    finally:
        os.close(fd)
