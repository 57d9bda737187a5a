"""Atomic file writes: a crash at any moment leaves either the old file or the whole new one.

The new content goes to a temporary file beside the target, is flushed and (with ``sync``)
fsynced, then renamed over the target, and the directory is fsynced so the rename itself
survives a power cut. Use ``sync=True`` for anything a checkpoint or a database row refers to:
the reference must never outlive the data.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import IO


def write_atomic(path: Path, write: Callable[[IO[bytes]], object], *, sync: bool = True) -> None:
    """Replace ``path`` with what ``write`` writes to the binary file it is given.

    ``sync=False`` skips both fsyncs: the file then survives the process being killed, not the
    machine losing power. On any error the temporary file is removed and the target untouched.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temp, "wb") as f:
            write(f)
            f.flush()
            if sync:
                os.fsync(f.fileno())
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    if sync:
        fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    """Make the entries of directory ``path`` (a rename into it, a new file) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
