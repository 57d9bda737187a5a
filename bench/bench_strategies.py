"""Benchmark of the aggregation math in ``fedserver.strategies``.

FedAvg target: K=100 updates of 1M float32 parameters averaged within 2x of a numpy
memory-bandwidth baseline on the same arrays (``acc += a`` over the K arrays). Candidate and
baseline runs are interleaved and the best of ``repeats`` is kept, so other load on the machine
inflates both rather than skewing the ratio. Also times each robust aggregator for several K.

    python bench/bench_strategies.py                 # full run
    python bench/bench_strategies.py --ks 10 --repeats 1 --n 100000    # quick look

``measure_fedavg`` is importable for a combined benchmark.

Krum, Bulyan, geometric median and centered clipping spend their time in one float64 Gram
matrix (a BLAS ``syrk`` per column block). On a machine whose cores are already busy, OpenBLAS's
worker threads make those calls several times slower than a single thread; compare runs with
``OPENBLAS_NUM_THREADS=1`` (the header prints the setting in force).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Mapping, Sequence
from functools import partial

import numpy as np

from fedserver.strategies import (
    ClientUpdate,
    FedAvg,
    Weights,
    bulyan,
    centered_clip,
    coordinate_median,
    fedavg,
    geometric_median,
    krum,
    trimmed_mean,
)

FEDAVG_TARGET_RATIO = 2.0


def make_updates(k: int, n: int, seed: int = 0) -> list[Weights]:
    """K single-tensor float32 updates of n parameters."""
    rng = np.random.default_rng(seed)
    return [[rng.standard_normal(n, dtype=np.float32)] for _ in range(k)]


def _baseline(updates: Sequence[Weights]) -> None:
    acc = np.zeros_like(updates[0][0])
    for u in updates:
        acc += u[0]


def _best_interleaved(fns: Mapping[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best wall time of each function, running them round-robin ``repeats`` times."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def measure_fedavg(k: int = 100, n: int = 1_000_000, repeats: int = 7) -> dict[str, float]:
    """Seconds for the baseline, uniform and weighted ``fedavg`` and a full ``FedAvg`` step.

    Returns ``baseline_s``, ``uniform_s``, ``weighted_s``, ``strategy_s`` (global + mean, through
    the Strategy interface) and ``uniform_ratio`` / ``weighted_ratio`` against the baseline.
    """
    updates = make_updates(k, n)
    samples = [float(s) for s in np.random.default_rng(1).integers(100, 1000, k)]
    client_updates = [
        ClientUpdate(client_id=str(i), weights=u, delta=u, num_samples=int(samples[i]))
        for i, u in enumerate(updates)
    ]
    global_weights: Weights = [np.zeros(n, dtype=np.float32)]
    strategy = FedAvg()
    best = _best_interleaved(
        {
            "baseline_s": lambda: _baseline(updates),
            "uniform_s": lambda: fedavg(updates),
            "weighted_s": lambda: fedavg(updates, samples),
            "strategy_s": lambda: strategy.aggregate(global_weights, client_updates),
        },
        repeats,
    )
    best["uniform_ratio"] = best["uniform_s"] / best["baseline_s"]
    best["weighted_ratio"] = best["weighted_s"] / best["baseline_s"]
    return best


def robust_aggregators(k: int) -> dict[str, Callable[[list[Weights]], Weights]]:
    """Each robust rule with representative parameters for a batch of k (f = k // 10)."""
    f = max(1, k // 10)
    rules: dict[str, Callable[[list[Weights]], Weights]] = {
        "median": coordinate_median,
        "trimmed_mean(beta=0.1)": lambda d: trimmed_mean(d, 0.1),
        f"krum(f={f})": lambda d: krum(d, f),
        f"multikrum(f={f},m=n-f)": lambda d: krum(d, f, None),
        "geomed": geometric_median,
        "centered_clip(tau=1,iters=3)": lambda d: centered_clip(d, 1.0),
    }
    if k >= 4 * f + 3:
        rules[f"bulyan(f={f})"] = lambda d: bulyan(d, f)
    return rules


def measure_robust(ks: Sequence[int], n: int, repeats: int) -> dict[int, dict[str, float]]:
    """Best seconds per robust aggregator, for each batch size in ``ks``."""
    results: dict[int, dict[str, float]] = {}
    for k in ks:
        updates = make_updates(k, n, seed=k)
        fns = {name: partial(rule, updates) for name, rule in robust_aggregators(k).items()}
        results[k] = _best_interleaved(fns, repeats)
    return results


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=100, help="updates for the FedAvg comparison")
    parser.add_argument("--n", type=int, default=1_000_000, help="parameters per update")
    parser.add_argument("--ks", type=int, nargs="+", default=[10, 25, 50, 100])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    threads = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    print(f"numpy {np.__version__}, {os.cpu_count()} CPUs, OPENBLAS_NUM_THREADS={threads}")
    fed = measure_fedavg(args.k, args.n, repeats=max(args.repeats, 3))
    print(f"FedAvg of K={args.k} x {args.n:,} float32 (best of {max(args.repeats, 3)}):")
    print(f"  baseline acc += a        {fed['baseline_s'] * 1e3:8.1f} ms")
    for kind in ("uniform", "weighted"):
        ratio = fed[f"{kind}_ratio"]
        verdict = "ok" if ratio <= FEDAVG_TARGET_RATIO else "OVER TARGET"
        print(
            f"  fedavg {kind:<17} {fed[f'{kind}_s'] * 1e3:8.1f} ms  "
            f"ratio {ratio:4.2f}x (target <= {FEDAVG_TARGET_RATIO}x: {verdict})"
        )
    print(f"  FedAvg.aggregate (w + mean) {fed['strategy_s'] * 1e3:5.1f} ms")

    print(f"\nRobust aggregators, {args.n:,} float32 params (best of {args.repeats}):")
    for k, timings in measure_robust(args.ks, args.n, args.repeats).items():
        for name, seconds in timings.items():
            print(f"  K={k:<4} {name:<30} {seconds * 1e3:9.1f} ms")


if __name__ == "__main__":
    main()
