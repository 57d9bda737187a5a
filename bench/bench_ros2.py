"""ROS 2 timing on this machine: control-loop period jitter and cmd_vel -> odom latency.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST python bench/bench_ros2.py [--steps 300]
        [--period 0.2] [--rate 1000] [--figure docs/results/ros2/timing.png]

A stand-in base (``python -m bridges.ros2.sim_base``, its own process, real time) is driven by
the ``ros2`` bridge over real DDS:

* **period jitter**: the wall time of each of ``--steps`` bridge steps against the control
  period (what the learner sees: one step = one period, plus the wait for fresh odometry);
* **cmd_vel -> odom latency**: the command alternates between two speeds every step; the
  latency of one change is the time from the bridge publishing it to the first odometry that
  reports the new speed (the stand-in ticks at ``--rate`` Hz, so up to one tick of it is the
  stand-in's own sampling, not the transport).

Prints medians, p99 and maxima; with ``--figure``, writes histograms of both.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from bridges import BridgeTimeoutError
from bridges.ros2 import Ros2Bridge


class _Watched(Ros2Bridge):
    """The bridge, recording when each odometry message and each command went out or came in."""

    def __init__(self, **options: Any) -> None:
        self.arrivals: list[tuple[float, float]] = []
        self.sends: list[tuple[float, float]] = []
        self._record = threading.Lock()
        super().__init__(**options)

    def _odometry_arrived(self, sample: Any, age: float = 0.0) -> None:
        with self._record:
            self.arrivals.append((time.monotonic(), float(sample.twist.twist.linear.x)))
        super()._odometry_arrived(sample, age)

    def _send(self, linear: float, angular: float) -> None:
        super()._send(linear, angular)
        with self._record:
            self.sends.append((time.monotonic(), linear))


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def _latencies(bridge: _Watched, levels: tuple[float, float]) -> list[float]:
    """For every change of the commanded speed, seconds until odometry reported it."""
    out = []
    with bridge._record:
        sends, arrivals = list(bridge.sends), list(bridge.arrivals)
    previous = None
    for t, linear in sends:
        if linear == previous or linear not in levels:
            previous = linear
            continue
        previous = linear
        seen = next((a for a, v in arrivals if a > t and abs(v - linear) < 1e-6), None)
        if seen is not None:
            out.append(seen - t)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--period", type=float, default=0.2)
    p.add_argument("--rate", type=float, default=1000.0, help="stand-in tick rate, Hz")
    p.add_argument("--figure", type=Path, help="write histograms here (PNG)")
    args = p.parse_args(argv)
    namespace = f"/bench_ros2_{os.getpid()}"
    base = subprocess.Popen(
        [sys.executable, "-m", "bridges.ros2.sim_base", "--namespace", namespace,
         "--rate", str(args.rate), "--rays", "0", "--arena-size", "1000"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        bridge = _Watched(namespace=namespace, period=args.period, max_linear=1.0)
        deadline = time.monotonic() + 30
        while True:
            try:
                bridge.state()
                break
            except BridgeTimeoutError:
                if time.monotonic() > deadline:
                    raise
        levels = (0.2, 0.4)
        durations = []
        for i in range(args.steps):
            started = time.monotonic()
            bridge.step(levels[i % 2], 0.0)
            durations.append(time.monotonic() - started)
        latency = _latencies(bridge, levels)
        bridge.close()
    finally:
        base.terminate()
        base.wait(timeout=10)
    jitter = [d - args.period for d in durations]
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} (1 min)")
    print(
        f"period {args.period * 1000:.0f} ms, {len(durations)} steps: step time median "
        f"{statistics.median(durations) * 1000:.2f} ms; jitter (step - period) median "
        f"{statistics.median(jitter) * 1000:.2f} ms, p99 {_percentile(jitter, 0.99) * 1000:.2f} "
        f"ms, max {max(jitter) * 1000:.2f} ms"
    )
    print(
        f"cmd_vel -> odom latency ({len(latency)} changes, stand-in at {args.rate:g} Hz): "
        f"median {statistics.median(latency) * 1000:.2f} ms, p99 "
        f"{_percentile(latency, 0.99) * 1000:.2f} ms, max {max(latency) * 1000:.2f} ms"
    )
    if args.figure is not None:
        _figure(args.figure, jitter, latency, args.period, args.rate)
        print(f"figure: {args.figure}")
    return 0


def _figure(
    path: Path, jitter: list[float], latency: list[float], period: float, rate: float
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.2))
    a.hist([j * 1000 for j in jitter], bins=40, color="#4477aa")
    a.set_xlabel(f"step time - period ({period * 1000:.0f} ms), ms")
    a.set_ylabel("steps")
    a.set_title("control-loop period jitter")
    b.hist([x * 1000 for x in latency], bins=40, color="#cc6677")
    b.set_xlabel(f"cmd_vel -> odom, ms (stand-in at {rate:g} Hz)")
    b.set_title("command to odometry latency")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
