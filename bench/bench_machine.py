"""How fast this machine is right now: a fixed CPU-bound loop, the cost of a system call and of
a loopback TCP round trip, and what touching memory costs.

The VMs we measure on change speed by up to 2.5x within minutes (the same Python loop took
0.68 s to 1.76 s on 2026-12-17 between 10:50 and 10:55, with no steal time reported), so a
benchmark's figures compare only with others taken at a similar loop time: this prints it
first, with its range. The loop alone does not say it all: much of the server's work is in
the kernel (epoll, sends and receives on loopback), whose costs move on their own. On
2026-12-17 at 12:50 the loop ran at its fastest seen (0.64 s) while 1,000-robot rounds took
1.7x the server CPU the same code took at 05:15 that morning; a system call cost ~550 ns and a
loopback round trip ~25 us, and after a few minutes of full load ~850 ns and ~40 us with the
loop only 10% slower. Both are printed after the loop.

Every transfer and aggregation figure in BENCHMARKS.md moves through memory a process has
just been given by the kernel (gRPC's receive buffers, a new update file's page cache, a
model's arrays). On a VM whose balloon driver reports freed pages to the host (virtio
free page reporting), a page freed long enough ago is taken back by the host, and the next
touch of it is a fault on the host too: much slower than reusing a page freed a moment ago.
This prints both, for 4 KiB pages and for transparent huge pages, and the settings behind
them. (On the VM of 2026-12-17 a 4 KiB fault cost ~4 us either way; huge pages cost a sixth
of that when reused at once, and more than 4 KiB pages when the host had taken them back.)

With ``--files DIR ...`` it also times what an update's file costs in each directory: a new
file written in 1 MiB writes (as the server writes an upload), the same file overwritten (a
spare file reused), and the file mapped and read once (the coordinator's pass). On
2026-12-18 a tmpfs in 4 KiB pages (the default ``huge=never``, as ``/dev/shm``) was slower
than ext4, and a tmpfs mounted with ``huge=within_size`` the fastest (fedserver/mounts.py).

    python bench/bench_machine.py [--mb 40] [--repeats 5] [--idle 3] [--files DIR ...]
"""

from __future__ import annotations

import argparse
import mmap
import os
import platform
import socket
import statistics
import time
from pathlib import Path

import numpy as np

from fedserver.mounts import mount_of

_PAGE = mmap.PAGESIZE


def touch(nbytes: int, huge: bool) -> float:
    """Seconds to map ``nbytes`` of anonymous memory and write one byte per page of it."""
    t0 = time.perf_counter()
    m = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)  # (not shmem)
    if huge and hasattr(mmap, "MADV_HUGEPAGE"):
        m.madvise(mmap.MADV_HUGEPAGE)
    # one write per page through a numpy view of the mapping: the faults, not a Python loop
    view = np.frombuffer(m, dtype=np.uint8)
    view[::_PAGE] = 1
    elapsed = time.perf_counter() - t0
    del view
    m.close()
    return elapsed


def python_loop(n: int = 10_000_000) -> float:
    """Seconds for ``n`` iterations of a Python loop adding integers (one core)."""
    t0 = time.perf_counter()
    total = 0
    for i in range(n):
        total += i
    return time.perf_counter() - t0


def syscall(n: int = 200_000) -> float:
    """Nanoseconds per ``getppid()`` from Python: a system call that does no work (~40 ns of
    it is the Python call)."""
    t0 = time.perf_counter()
    for _ in range(n):
        os.getppid()
    return (time.perf_counter() - t0) / n * 1e9


def loopback_round_trip(n: int = 20_000) -> float:
    """Microseconds per 1-byte round trip over TCP on 127.0.0.1 to a forked echo process
    (Nagle off): what a small gRPC call pays the kernel at least twice."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    port = listener.getsockname()[1]
    pid = os.fork()
    if pid == 0:  # the echo: until the parent closes
        try:
            peer = socket.create_connection(("127.0.0.1", port))
            peer.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while byte := peer.recv(1):
                peer.sendall(byte)
        finally:
            os._exit(0)
    try:
        conn, _ = listener.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        t0 = time.perf_counter()
        for _ in range(n):
            conn.sendall(b"x")
            conn.recv(1)
        elapsed = time.perf_counter() - t0
        conn.close()
    finally:
        listener.close()
        os.waitpid(pid, 0)
    return elapsed / n * 1e6


def file_costs(directory: Path, nbytes: int, repeats: int) -> tuple[float, float, float]:
    """Median seconds to write a new ``nbytes`` file in 1 MiB writes, to overwrite it, and
    to map it and read it once, in ``directory``."""
    chunk = os.urandom(min(1 << 20, nbytes))
    path = directory / f".bench-machine-{os.getpid()}"
    new: list[float] = []
    again: list[float] = []
    read: list[float] = []
    try:
        for _ in range(repeats):
            path.unlink(missing_ok=True)
            for times in (new, again):
                start = time.perf_counter()
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
                try:
                    for _ in range(nbytes // len(chunk)):
                        os.write(fd, chunk)
                    times.append(time.perf_counter() - start)
                    if times is again:
                        start = time.perf_counter()
                        with mmap.mmap(fd, 0, access=mmap.ACCESS_READ) as m:
                            np.frombuffer(m, dtype=np.uint64).sum()  # one pass (wrapping)
                        read.append(time.perf_counter() - start)
                finally:
                    os.close(fd)
    finally:
        path.unlink(missing_ok=True)
    return statistics.median(new), statistics.median(again), statistics.median(read)


def _setting(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mb", type=int, default=40, help="memory touched per measurement")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--idle",
        type=float,
        default=3.0,
        help="seconds the memory stays freed before a 'fresh' run",
    )
    parser.add_argument(
        "--files",
        nargs="+",
        type=Path,
        default=[],
        metavar="DIR",
        help="also time a --mb file written, overwritten and read back in each DIR",
    )
    args = parser.parse_args()
    for directory in args.files:
        if not directory.is_dir():
            parser.error(f"--files: {directory} is not a directory")
    nbytes = args.mb << 20
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cores, kernel {platform.release()}; "
        f"{time.strftime('%Y-%m-%d %H:%M')}"
    )
    loops = [python_loop() for _ in range(args.repeats)]
    print(
        f"  CPU: a 10M-iteration Python loop takes {statistics.median(loops):.2f} s "
        f"({min(loops):.2f}-{max(loops):.2f})"
    )
    calls = [syscall() for _ in range(args.repeats)]
    print(
        f"  kernel: a system call (getppid) takes {statistics.median(calls):.0f} ns "
        f"({min(calls):.0f}-{max(calls):.0f})"
    )
    trips = [loopback_round_trip() for _ in range(args.repeats)]
    print(
        f"  loopback TCP: a 1-byte round trip takes {statistics.median(trips):.1f} us "
        f"({min(trips):.1f}-{max(trips):.1f})"
    )
    print(f"  transparent huge pages: {_setting('/sys/kernel/mm/transparent_hugepage/enabled')}")
    reporting = "/sys/module/page_reporting/parameters"
    if Path(reporting).is_dir():
        order = int(_setting(f"{reporting}/page_reporting_order"))
        print(f"  free page reporting: on (freed blocks of {(_PAGE << order) >> 20} MiB and up)")
    else:
        print("  free page reporting: not in this kernel")
    print(f"\nTouching {args.mb} MiB, {args.repeats} times each, median (range) in ms per 100 MiB")
    for huge in (False, True):
        fresh, reused = [], []
        for _ in range(args.repeats):
            time.sleep(args.idle)  # the freed pages may go back to the host meanwhile
            fresh.append(touch(nbytes, huge))
            reused.append(touch(nbytes, huge))  # the pages the last run freed, at once
        for label, runs in (("after an idle pause", fresh), ("right after a free", reused)):
            per = [r * 1e3 * 100 / args.mb for r in runs]
            print(
                f"  {'huge pages' if huge else '4 KiB pages'}, {label:20s} "
                f"{statistics.median(per):7.1f} ({min(per):.1f}-{max(per):.1f})"
            )
    if args.files:
        print(f"\nA {args.mb} MiB file, {args.repeats} times each, median ms")
    for directory in args.files:
        mount = mount_of(directory)
        new, again, read = file_costs(directory, nbytes, args.repeats)
        print(
            f"  {directory!s:24s} ({mount.describe() if mount else '?'}): "
            f"written new {new * 1e3:.1f}, overwritten {again * 1e3:.1f}, "
            f"mapped and read {read * 1e3:.1f}"
        )


if __name__ == "__main__":
    main()
