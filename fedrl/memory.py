"""Allocator tuning for the processes that move models: the server and the robots.

A model moves in ~1 MiB gRPC messages, and every message becomes a fresh Python ``bytes`` of
that size (gRPC's copy out of its receive buffers). glibc serves such a block from its heap,
but returns the heap's free top to the kernel as soon as it exceeds ``M_TRIM_THRESHOLD``
(by default twice the current ``mmap`` threshold, so about 2 MiB once 1 MiB blocks have been
freed): the next message then faults its pages in again, zero-filled by the kernel. On the
VMs we measure on a 4 KiB page fault costs ~3.7 us, and a 40 MB download took ~8,000 of
them: 42-56 ms per download instead of 20-28 ms (``bench/bench_federation.py --only
transfer``, see BENCHMARKS.md).

:func:`tune_malloc` fixes both thresholds (fixing them also turns off glibc's dynamic
adjustment): blocks under 4 MiB come from the heap, and up to 64 MiB of freed heap per malloc
arena is kept for reuse instead of being returned. Larger blocks (a model's arrays) are still
mapped directly, and numpy still asks for huge pages for them. The cost is that a process
keeps up to 64 MiB per arena it has used of memory it freed.

It changes the whole process, so the library never calls it by itself: the ``fedserver``,
``fedclient`` and ``fedsim.robot`` commands (the processes ``fedsim`` starts) call it at
start. A program that
embeds ``FederationClient`` may call it too. ``FEDRL_MALLOC_TUNING=0`` turns it off.
"""

from __future__ import annotations

import ctypes
import os
import platform
import threading

MMAP_THRESHOLD = 4 << 20
"""Blocks from this size on are mapped directly (numpy arrays of a large model)."""
TRIM_THRESHOLD = 64 << 20
"""Free heap kept per arena before glibc returns it to the kernel."""

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_lock = threading.Lock()
_applied: bool | None = None


def tune_malloc() -> bool:
    """Set glibc's mmap and trim thresholds (see the module's text), once per process.

    Returns True if they are set: False with another C library (musl, macOS), without
    ``mallopt``, if glibc refused a value, or with ``FEDRL_MALLOC_TUNING=0`` in the
    environment."""
    global _applied
    with _lock:
        if _applied is None:
            _applied = _apply()
        return _applied


def _apply() -> bool:
    if os.environ.get("FEDRL_MALLOC_TUNING", "1").strip() in ("0", "false", "no", "off"):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (AttributeError, OSError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 on a refused value
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
