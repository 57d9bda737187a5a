"""What the benchmarks share: a fedserver in its own process, credentials for simulated
robots, and models of a given size. Loopback only."""

from __future__ import annotations

import itertools
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_machine import loopback_round_trip, python_loop, syscall

from fedclient.client import ClientCredentials
from fedserver.auth import CredentialDB

OPERATOR = "operator"
PAPER_LAYERS = (7, 128, 128, 64, 64, 32, 32, 3)
"""The paper's Q-network: 7 inputs, six hidden layers, 3 actions (33,187 parameters)."""


def machine_speed() -> str:
    """One line on how fast the machine is now (about 0.6 s to take): the CPU loop, a system
    call and a loopback round trip of ``bench_machine.py``, shorter. The VM's speed drifts by up
    to 2x within an hour, so a benchmark prints this before and after its figures: two figures
    compare only when these lines do (see BENCHMARKS.md)."""
    loop = min(python_loop(2_000_000) for _ in range(3)) * 5  # (as the 10M loop would take)
    call = statistics.median(syscall(50_000) for _ in range(3))
    trip = statistics.median(loopback_round_trip(2_000) for _ in range(3))
    return (
        f"machine speed at {time.strftime('%H:%M')}: 10M-iteration loop {loop:.2f} s, "
        f"system call {call:.0f} ns, loopback round trip {trip:.1f} us"
    )


def cpu_ticks() -> list[int]:
    """The machine's CPU time so far, in clock ticks, from ``/proc/stat``: user, nice, system,
    idle, iowait, irq, softirq, steal (empty where there is no ``/proc/stat``)."""
    try:
        with open("/proc/stat") as fh:
            return [int(v) for v in fh.readline().split()[1:9]]
    except (OSError, ValueError):
        return []


def cpu_share(before: list[int], after: list[int]) -> str:
    """How the machine's CPU time went between two :func:`cpu_ticks`: what the hypervisor
    took (steal: a vCPU waiting for the host) and what was idle. A benchmark slower than its
    twin with steal in it was slowed from outside the VM."""
    spent = [b - a for a, b in zip(before, after, strict=False)]
    total = sum(spent)
    if len(spent) < 8 or total <= 0:
        return "CPU share unknown (no /proc/stat)"
    return f"steal {100 * spent[7] / total:.1f} %, idle {100 * (spent[3] + spent[4]) / total:.1f} %"


def mlp_model(layers: tuple[int, ...] = PAPER_LAYERS, seed: int = 0) -> dict[str, np.ndarray]:
    """Float32 weights shaped like an MLP with these layer widths."""
    rng = np.random.default_rng(seed)
    model = {}
    for i, (a, b) in enumerate(itertools.pairwise(layers)):
        model[f"net.{i}.weight"] = rng.standard_normal((b, a), dtype=np.float32) * 0.1
        model[f"net.{i}.bias"] = np.zeros(b, np.float32)
    return model


def flat_model(params: int, tensors: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    size = params // tensors
    return {f"layer{i}.weight": rng.standard_normal(size, dtype=np.float32) for i in range(tensors)}


def provision_tokens(state_dir: Path, ids: list[str]) -> dict[str, str]:
    """Tokens for ``ids`` (robots) and for the operator, in ``state_dir`` (before or while
    the server runs), as ``fedserver robots add`` issues them."""
    db = CredentialDB(state_dir)
    try:
        tokens = {cid: db.add(cid) for cid in ids}
        tokens[OPERATOR] = db.add(OPERATOR, "operator")
    finally:
        db.close()
    return tokens


def token_credentials(token: str | None) -> ClientCredentials | None:
    return None if token is None else ClientCredentials(token=token)


class ServerProcess:
    """``fedserver`` on 127.0.0.1 in its own process, JSON log to a file; samples its
    resident memory (peak, from /proc) while it runs."""

    def __init__(self, workdir: Path, *args: str, state_dir: Path | None = None) -> None:
        self.workdir = workdir
        self.state_dir = state_dir or workdir / "state"
        self.log = workdir / "server.log"
        port_file = workdir / "port"
        port_file.unlink(missing_ok=True)
        with open(self.log, "wb") as fh:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "fedserver.cli", "--listen", "127.0.0.1:0",
                 "--state-dir", str(self.state_dir), "--port-file", str(port_file),
                 "--log-format", "json", *args],
                stdout=subprocess.DEVNULL,
                stderr=fh,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )  # fmt: skip
        for _ in range(600):
            if port_file.exists():
                self.target = f"127.0.0.1:{int(port_file.read_text())}"
                break
            if self.proc.poll() is not None:
                raise RuntimeError(f"fedserver exited: {self.log.read_text()[-2000:]}")
            time.sleep(0.05)
        else:
            self.proc.kill()
            raise RuntimeError("fedserver did not start")
        self.peak_rss = 0
        self.peak_anon = 0
        """Peak of the server's anonymous resident memory (RssAnon, sampled): its own
        allocations, without the page cache of the files it maps."""
        self.cpu_seconds = 0.0
        """User + system CPU time of the server so far (sampled with the memory)."""
        self.cpu_samples: list[tuple[float, float]] = []
        """(Unix time, CPU seconds so far), every 0.2 s."""
        self._sampler = threading.Thread(target=self._sample, daemon=True)
        self._sampler.start()

    def _sample(self) -> None:
        tick = os.sysconf("SC_CLK_TCK")
        while self.proc.poll() is None:
            try:
                with open(f"/proc/{self.proc.pid}/status") as fh:
                    for line in fh:
                        if line.startswith("VmHWM:"):
                            self.peak_rss = max(self.peak_rss, int(line.split()[1]) << 10)
                        elif line.startswith("RssAnon:"):
                            self.peak_anon = max(self.peak_anon, int(line.split()[1]) << 10)
                with open(f"/proc/{self.proc.pid}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
                self.cpu_seconds = (int(fields[11]) + int(fields[12])) / tick
                self.cpu_samples.append((time.time(), self.cpu_seconds))
            except (OSError, IndexError, ValueError):
                return
            time.sleep(0.2)

    def cpu_now(self) -> float:
        """The server's user + system CPU seconds, read now."""
        with open(f"/proc/{self.proc.pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def faults_now(self) -> int:
        """The server's minor page faults so far (a page the kernel had to map in)."""
        with open(f"/proc/{self.proc.pid}/stat") as fh:
            return int(fh.read().rsplit(")", 1)[1].split()[7])

    def cpu_between(self, start: float, end: float) -> float:
        """Server CPU seconds used between two Unix times (to the sampling's 0.2 s)."""

        def at(t: float) -> float:
            before = [cpu for when, cpu in self.cpu_samples if when <= t]
            return before[-1] if before else 0.0

        return at(end) - at(start)

    def events(self, name: str) -> list[dict[str, Any]]:
        """The server's log events called ``name`` (JSON lines), in order."""
        out = []
        for line in self.log.read_text().splitlines():
            if line.startswith("{"):
                event = json.loads(line)
                if event.get("event") == name:
                    out.append(event)
        return out

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)
