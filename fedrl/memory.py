"""Allocator and collector tuning for the processes that move models: the server and the robots.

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

:func:`tune_gc` is for the server only. Every gRPC call leaves reference cycles behind (its
coroutines, futures and gRPC's own call state). With 1,000 robots CPython's collector, at
its default thresholds (700, 10, 10), ran ~820 young, 75 middle and 6 full passes in 8
rounds of the paper's network, the full ones 60-90 ms each: 1.1-1.8 s of the server's 22-34
s of CPU (``bench/fleet_load.py --robots 1000``, BENCHMARKS.md). The server calls it once
its state is loaded: what it holds then (modules, configuration, the loaded state) is
frozen out of every later pass, and the passes are spaced out (:data:`GC_THRESHOLDS`),
which halves the collector's time. Cycles are still collected, only in larger batches: the
server's peak memory stayed within ~2 % with 133 kB and 4 MB models. The robots' processes
are left alone: theirs make few cycles (their collector took 1-2 % of their CPU, its full
passes only while the learner's libraries were imported). ``FEDRL_GC_TUNING=0`` turns it
off.
"""

from __future__ import annotations

import ctypes
import gc
import os
import platform
import threading

MMAP_THRESHOLD = 4 << 20
"""Blocks from this size on are mapped directly (numpy arrays of a large model)."""
TRIM_THRESHOLD = 64 << 20
"""Free heap kept per arena before glibc returns it to the kernel."""

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
GC_THRESHOLDS = (10_000, 10, 100)
"""The collector's thresholds once tuned: a young pass every 10,000 net new objects, a middle
one every 10 young passes, a full one every 100 middle passes (the default: 700, 10, 10)."""

_lock = threading.Lock()
_applied: bool | None = None
_gc_applied: bool | None = None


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
    if _off("FEDRL_MALLOC_TUNING"):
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


def tune_gc() -> bool:
    """Freeze what the process holds and space the collector's passes out (see the module's
    text), once per process: a later call changes nothing. Call it when the process is set
    up: objects it holds then are never visited by the collector again, so a cycle among
    them is never freed.

    Returns True if applied, False with ``FEDRL_GC_TUNING=0`` in the environment."""
    global _gc_applied
    with _lock:
        if _gc_applied is None:
            _gc_applied = not _off("FEDRL_GC_TUNING")
            if _gc_applied:
                gc.collect()  # (nothing already garbage is frozen)
                gc.freeze()
                gc.set_threshold(*GC_THRESHOLDS)
        return _gc_applied


def _off(variable: str) -> bool:
    return os.environ.get(variable, "1").strip().lower() in ("0", "false", "no", "off")
