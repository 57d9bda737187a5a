"""Silence what a C extension prints, at the file-descriptor level.

pybullet writes its build banner and URDF-loader warnings with C ``printf`` straight to file
descriptors 1 and 2, past ``sys.stdout``; that text would corrupt machine-readable output.
:func:`quiet_fds` points both descriptors at ``/dev/null`` for the duration of a block (flushing
Python's and C's buffers on the way in and out) and restores them afterwards. It affects the
whole process, so wrap only short calls (import, connect, load, disconnect).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator

_libc: ctypes.CDLL | None
try:
    _libc = ctypes.CDLL(None)
except OSError:  # pragma: no cover - no C library to flush (not on Linux/macOS)
    _libc = None


def _flush_all() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    if _libc is not None:
        with contextlib.suppress(Exception):
            _libc.fflush(None)


@contextlib.contextmanager
def quiet_fds() -> Iterator[None]:
    """Discard everything written to fds 1 and 2 inside the block."""
    _flush_all()
    try:
        saved = (os.dup(1), os.dup(2))
    except OSError:  # a descriptor is closed: nothing to protect
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        _flush_all()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
