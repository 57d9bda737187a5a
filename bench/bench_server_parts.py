"""Two parts of the server's work per update, timed alone; prints its figures (asserts nothing).

1. The running mean of FedAvg / FedBuff (``fedserver.strategies.streaming.RunningMean``): one
   fold of a 10M-parameter update (4 tensors of float32, as ``bench_federation.py`` sends)
   and the mean at a round's close, medians of ``--repeats``.
2. The state database under a burst of small updates (``StateStore.save_update``, the paper's
   network is saved on the event loop), with a WAL checkpoint started in another thread every
   256 updates as the coordinator does: the latency of each of ``--updates`` inserts, median,
   p99, the slowest, and how many took over 2 ms (SQLite's automatic WAL checkpoint, when it
   ran inside an insert, showed there as ~15 ms stalls), then the version's commit.
   ``--state-root`` puts the state dir on another file system (default: the temp dir's).

Run: ``OPENBLAS_NUM_THREADS=1 python bench/bench_server_parts.py [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fedserver.store import StateStore, UpdateRecord
from fedserver.strategies import RunningMean


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def bench_running_mean(params: int, repeats: int) -> None:
    rng = np.random.default_rng(0)
    base = [rng.standard_normal(params // 4, dtype=np.float32) for _ in range(4)]
    update = [b + np.float32(1e-3) for b in base]
    stream = RunningMean(base)
    ids = iter(range(1 << 30))
    fold = _median_ms(lambda: stream.fold(f"u{next(ids)}", update, base, 1.0, 1.0), repeats)
    weighted = _median_ms(lambda: stream.fold(f"u{next(ids)}", update, base, 3.0, 3.0), repeats)
    mean = _median_ms(stream.mean, repeats)
    print(f"\n[1] Running mean of a {params:,}-parameter model (4 float32 tensors)")
    print(f"    fold, coefficient 1          {fold:8.2f} ms")
    print(f"    fold, coefficient 3          {weighted:8.2f} ms")
    print(f"    mean at the close            {mean:8.2f} ms")


def bench_inserts(updates: int, state_root: str | None) -> None:
    with tempfile.TemporaryDirectory(dir=state_root) as tmp:
        store = StateStore(Path(tmp) / "state")
        try:
            store.commit_version(0, {"w": np.zeros(10, np.float32)}, round_number=0)
            arrays = {"w": np.zeros(10, np.float32)}
            times = []
            checkpoint: threading.Thread | None = None
            # (a store older than StateStore.checkpoint left it to SQLite, inside the inserts)
            run_checkpoint = getattr(store, "checkpoint", None)
            for i in range(updates):
                due = i % 256 == 255 and (checkpoint is None or not checkpoint.is_alive())
                if run_checkpoint is not None and due:
                    checkpoint = threading.Thread(target=run_checkpoint)
                    checkpoint.start()
                record = UpdateRecord(
                    update_id=f"u{i:07d}",
                    client_id=f"robot-{i % 1000}",
                    round=1,
                    base_version=0,
                    num_samples=1,
                    metrics={"loss": 0.5},
                    received=time.time(),
                )
                t0 = time.perf_counter()
                store.save_update(record, arrays)
                times.append(time.perf_counter() - t0)
            if checkpoint is not None:
                checkpoint.join()
            t0 = time.perf_counter()
            ids = [f"u{i:07d}" for i in range(updates)]
            store.commit_version(1, arrays, round_number=1, applied=ids)
            commit = time.perf_counter() - t0
        finally:
            store.close()
    times.sort()
    slow = sum(t > 2e-3 for t in times)
    print(f"\n[2] {updates:,} small updates saved in a row, state dir under {state_root or 'TMP'}")
    print(
        f"    per insert: median {statistics.median(times) * 1e6:.0f} us, p99 "
        f"{times[int(len(times) * 0.99)] * 1e6:.0f} us, slowest {times[-1] * 1e3:.2f} ms, "
        f"{slow} over 2 ms"
    )
    print(f"    the version's commit (every update marked applied): {commit * 1e3:.0f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--updates", type=int, default=5000)
    parser.add_argument("--state-root", default=None)
    args = parser.parse_args()
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
        f", numpy {np.__version__}; {time.strftime('%Y-%m-%d')}"
    )
    bench_running_mean(1_000_000 if args.quick else 10_000_000, 3 if args.quick else args.repeats)
    bench_inserts(500 if args.quick else args.updates, args.state_root)


if __name__ == "__main__":
    main()
