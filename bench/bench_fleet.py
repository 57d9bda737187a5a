"""Robots per core: one fedsim run of N robots, on the processes and on the Ray backend.

Each measurement is one whole ``fedsim`` run (a federated fleet of N robots training and
evaluating, no report) as a user would start it; the Ray backend starts its own local
instance. Prints, for every backend and N, the median over the repeats of the command's wall
time (Ray's start and stop included), of the run's wall time (``wall_time.json``: servers and
robots only) and of robot episodes per second per core, then the Ray backend's overhead
against processes. Two more figures tell the backend from the machine: the training speed
one robot reported (its ``eps_per_s``, start-up excluded) and the time fedsim took to write
the operator's initial model (``fedclient init-model``, the same work on either backend: a
gauge of how busy the machine was). The load average before each run is printed too: on a
shared machine, compare only runs taken at the same load.

    python bench/bench_fleet.py [--robots 4,8,16] [--repeats 3] [--backends processes,ray]
                                [--episodes 20] [--json]

Ray's own servers listen on every interface: as root (with util-linux's ``unshare``), every
run, of either backend, is made in a private network and PID namespace whose only interface
is loopback, so nothing is reachable from elsewhere and nothing outlives the run
(``--no-namespace``: run as is). The local Ray instance gets a token of its own
(``RAY_AUTH_TOKEN_PATH`` in the run's temporary directory), never ``~/.ray``, and runs
without Ray's memory monitor (processes have no such killer).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def run_once(backend: str, robots: int, args: argparse.Namespace) -> dict[str, float]:
    """One fedsim run; its wall times and throughput."""
    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        out = Path(tmp) / "run"
        command = [
            sys.executable, "-m", "fedsim", "--agents", str(robots),
            "--episodes", str(args.episodes), "--round-every", str(args.episodes // 2),
            "--eval-episodes", str(args.eval_episodes),
            "--max-episode-steps", str(args.max_steps),
            "--learner", f"burn_in={args.burn_in}", "--no-report", "--out", str(out),
            "--backend", backend,
        ]  # fmt: skip
        if backend == "ray":
            command += ["--robot-cpus", str(args.robot_cpus)]
        if args.namespace:
            command = [*NAMESPACE, *command]
        load = os.getloadavg()[0]
        start = time.perf_counter()
        done = subprocess.run(command, capture_output=True, text=True, env=_env(Path(tmp)))
        command_s = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"{backend} x{robots} failed:\n{done.stderr[-3000:]}")
        run_s = json.loads((out / "wall_time.json").read_text())["seconds"]
        gauge = _mtime(out / "server" / "init.npz") - _mtime(out / "fedsim.json")
        training = statistics.median(
            _training_speed(log) for log in out.glob("agents/*/client.log")
        )
    episodes = robots * (args.episodes + args.eval_episodes)
    cores = os.cpu_count() or 1
    return {
        "load": load,
        "command_s": command_s,
        "run_s": run_s,
        "episodes_per_s_per_core": episodes / run_s / cores,
        "robot_episodes_per_s": training,
        "init_model_s": gauge,
    }


def _mtime(path: Path) -> float:
    return path.stat().st_mtime


def _training_speed(log: Path) -> float:
    """The median training speed a robot reported (``eps_per_s=`` of its progress lines)."""
    speeds = [float(m) for m in re.findall(r"eps_per_s=([0-9.]+)", log.read_text())]
    return statistics.median(speeds) if speeds else math.nan


NAMESPACE = ["unshare", "--net", "--pid", "--mount", "--fork", "--mount-proc", "--kill-child",
             "sh", "-c", 'ip link set lo up && "$@"', "sh"]  # fmt: skip
"""A private network and PID namespace: loopback only; everything in it dies with it."""


def _env(tmp: Path) -> dict[str, str]:
    token = tmp / "ray-token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    return {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RAY_USAGE_STATS_ENABLED": "0",
        "RAY_AUTH_TOKEN_PATH": str(token),
        # Ray's memory monitor kills workers once the node's memory (shared and tmpfs
        # included) is 95% used; processes have no such killer, so the comparison runs
        # without it
        "RAY_memory_monitor_refresh_ms": "0",
    }


def _namespaces_work() -> bool:
    if not shutil.which("unshare"):
        return False
    probe = subprocess.run([*NAMESPACE, "true"], capture_output=True)
    return probe.returncode == 0


def _median(runs: list[dict[str, float]], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="4,8,16", help="fleet sizes")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backends", default="processes,ray")
    parser.add_argument("--episodes", type=int, default=20, help="training episodes, 2 rounds")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=50, help="episode limit")
    parser.add_argument("--burn-in", type=int, default=200, help="steps before learning")
    parser.add_argument("--robot-cpus", type=float, default=1.0, help="with the ray backend")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--no-namespace",
        dest="namespace",
        action="store_false",
        help="run fedsim as is (Ray's servers then listen on every interface)",
    )
    args = parser.parse_args()
    if args.namespace and not _namespaces_work():
        parser.error("needs root and unshare for a private network namespace (or --no-namespace)")
    sizes = [int(n) for n in args.robots.split(",")]
    backends = args.backends.split(",")
    results: dict[str, dict[int, list[dict[str, float]]]] = {
        b: {n: [] for n in sizes} for b in backends
    }
    for _ in range(args.repeats):  # interleaved, so that load changes hit every cell alike
        for n in sizes:
            for backend in backends:
                run = run_once(backend, n, args)
                results[backend][n].append(run)
                if not args.json:
                    line = (
                        f"command {run['command_s']:.1f} s, run {run['run_s']:.1f} s, training "
                        f"{run['robot_episodes_per_s']:.2f} episodes/s, init-model "
                        f"{run['init_model_s']:.1f} s"
                    )
                    print(f"  {backend:9s} x{n:<3d} load {run['load']:.2f}: {line}", flush=True)
    keys = ("load", "command_s", "run_s", "episodes_per_s_per_core", "robot_episodes_per_s",
            "init_model_s")  # fmt: skip
    summary: dict[str, Any] = {
        b: {n: {k: _median(runs, k) for k in keys} for n, runs in by_n.items()}
        for b, by_n in results.items()
    }
    if args.json:
        print(json.dumps({"args": vars(args), "cores": os.cpu_count(), "median": summary}))
        return
    print("backend   robots  load  command s  run s  robot-episodes/s/core  "
          "training episodes/s (one robot)  init-model s")  # fmt: skip
    for b, by_n in summary.items():
        for n, m in by_n.items():
            print(f"{b:9s} {n:6d} {m['load']:5.2f} {m['command_s']:9.1f} {m['run_s']:6.1f} "
                  f"{m['episodes_per_s_per_core']:8.2f} {m['robot_episodes_per_s']:20.2f} "
                  f"{m['init_model_s']:20.1f}")  # fmt: skip
    if {"processes", "ray"} <= set(summary):
        for n in sizes:
            p, r = summary["processes"][n], summary["ray"][n]
            print(f"ray / processes, {n} robots: command {r['command_s'] / p['command_s']:.2f}x, "
                  f"run {r['run_s'] / p['run_s']:.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
