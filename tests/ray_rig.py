"""A Ray cluster of two nodes on this machine, for the Ray backend's tests, and nothing else.

Everything runs in a private network, PID and mount namespace (``unshare``, as root): its only
interface is loopback, so Ray (whose servers bind every interface) and the federation servers
are reachable from nowhere else and cannot collide with another run's ports; ``ray stop``
inside sees only the namespace's processes; and when the namespace's first process is killed
the kernel kills every process left in it, so nothing outlives the tests (the first process,
which reaps the namespace's orphans, also dies with pytest, and lives at most
:data:`LIFETIME` seconds).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fedsim.backends.processes import die_with_parent

LIFETIME = 900
INIT = """
import os, subprocess, sys, time
subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
open(sys.argv[1], "w").close()
deadline = time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline:  # the namespace's init: reap the orphans
    try:
        if os.waitpid(-1, os.WNOHANG)[0] == 0:
            time.sleep(0.05)
    except ChildProcessError:
        time.sleep(0.05)
"""
HEAD = "127.0.0.1:6379"
RAY = str(Path(sys.executable).with_name("ray"))


def _stat(pid: int) -> list[str]:
    """Fields of /proc/PID/stat after the command name (state first); [] once gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return []


def ppid(pid: int) -> int:
    fields = _stat(pid)
    return int(fields[1]) if fields else 0


def alive(pid: int) -> bool:
    fields = _stat(pid)
    return bool(fields) and fields[0] != "Z"


class Namespace:
    """A private network, PID and mount namespace (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        ready = root / "namespace-ready"
        self.holder = subprocess.Popen(
            ["unshare", "--net", "--pid", "--mount", "--fork", "--mount-proc", "--kill-child",
             sys.executable, "-c", INIT, str(ready), str(LIFETIME)],
            preexec_fn=die_with_parent,
        )  # fmt: skip
        deadline = time.monotonic() + 10
        while not ready.exists() and self.holder.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        children = [p for p in self._all() if _stat(p)[1:2] == [str(self.holder.pid)]]
        if not ready.exists() or not children:
            self.close()
            raise RuntimeError("the namespace did not come up")
        self.init = children[0]
        self.ns = os.readlink(f"/proc/{self.init}/ns/pid")

    @staticmethod
    def _all() -> list[int]:
        return [int(p.name) for p in Path("/proc").glob("[0-9]*")]

    def command(self, args: Sequence[str], cwd: Path) -> list[str]:
        return ["nsenter", f"--target={self.init}", "--net", "--pid", "--mount", f"--wd={cwd}",
                "--", *args]  # fmt: skip

    def run(self, args: Sequence[str], cwd: Path, **kw: Any) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self.command(args, cwd), text=True, capture_output=True, **kw)

    def popen(self, args: Sequence[str], cwd: Path, **kw: Any) -> subprocess.Popen[str]:
        return subprocess.Popen(self.command(args, cwd), text=True, **kw)

    def processes(self) -> dict[int, str]:
        """Every live process in the namespace (host PIDs) with its command line."""
        found = {}
        for pid in self._all():
            try:
                if os.readlink(f"/proc/{pid}/ns/pid") != self.ns or not alive(pid):
                    continue
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            found[pid] = cmdline.decode(errors="replace").strip()
        return found

    def host_pid(self, pid: int) -> int:
        """The PID (as this test sees it) of the namespace's process ``pid``."""
        for host in self.processes():
            try:
                status = Path(f"/proc/{host}/status").read_text()
            except OSError:
                continue
            line = next(x for x in status.splitlines() if x.startswith("NSpid:"))
            if line.split()[-1] == str(pid):
                return host
        raise LookupError(f"no process {pid} in the namespace")

    def close(self) -> None:
        """Kill the namespace's first process: the kernel kills all the others."""
        with_init = getattr(self, "init", None)
        if with_init is not None and alive(with_init):
            os.kill(with_init, signal.SIGKILL)
        self.holder.kill()
        self.holder.wait(timeout=30)


def ray_env(root: Path) -> dict[str, str]:
    """The environment of Ray and fedsim in the namespace: a token of the cluster's own,
    temporary files under ``root``, ROS 2 kept on the node."""
    token = root / "auth_token"
    if not token.exists():
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
    (root / "tmp").mkdir(exist_ok=True)
    return {
        **os.environ,
        "RAY_AUTH_TOKEN_PATH": str(token),
        "RAY_USAGE_STATS_ENABLED": "0",
        "TMPDIR": str(root / "tmp"),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "OMP_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
        # a lost node is noticed in seconds, not in the default half minute
        "RAY_health_check_period_ms": "500",
        "RAY_health_check_timeout_ms": "1000",
        "RAY_health_check_failure_threshold": "3",
    }


class Cluster:
    """A head and a worker node (2 CPUs each) in a :class:`Namespace`."""

    def __init__(self, ns: Namespace, root: Path) -> None:
        self.ns, self.root, self.env = ns, root, ray_env(root)
        self._start("--head", "--port", HEAD.rsplit(":", 1)[1], "--include-dashboard", "false",
                    "--temp-dir", str(root / "ray"))  # fmt: skip
        self.worker: set[int] = set()
        self.start_worker()

    def _start(self, *args: str) -> set[int]:
        """``ray start ARGS``; returns the PIDs of the daemons it left running (the node's
        raylet and log monitor, whose parent is the namespace's first process)."""
        before = set(self.ns.processes())
        done = self.ns.run(
            [RAY, "start", "--node-ip-address", "127.0.0.1", "--num-cpus", "2",
             "--object-store-memory", str(80 * 2**20), "--disable-usage-stats", *args],
            self.root, env=self.env, timeout=120,
        )  # fmt: skip
        if done.returncode != 0:
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{done.stderr[-3000:]}")
        return {p for p in set(self.ns.processes()) - before if ppid(p) == self.ns.init}

    def start_worker(self) -> None:
        self.worker = self._start("--address", HEAD)

    def worker_raylet(self) -> int:
        processes = self.ns.processes()
        (pid,) = [p for p in self.worker if "/raylet " in processes.get(p, "") + " "]
        return pid

    def kill_worker(self) -> None:
        """The worker node's machine is gone: its Ray processes (and so its actors and
        their robots) die at once."""
        raylet = self.worker_raylet()
        doomed = {p for p in self.ns.processes() if ppid(p) == raylet} | self.worker
        for pid in doomed:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)

    def fedsim(self, args: Sequence[str], **kw: Any) -> subprocess.Popen[str]:
        return self.ns.popen([sys.executable, "-m", "fedsim", *args], self.root, env=self.env, **kw)

    def stop(self) -> None:
        self.ns.run([RAY, "stop", "--force"], self.root, env=self.env, timeout=60)


def namespaces_work() -> bool:
    """Whether this machine lets us make the namespaces (root, util-linux)."""
    if not all(shutil.which(t) for t in ("unshare", "nsenter", "ip")):
        return False
    probe = ["unshare", "--net", "--pid", "--mount", "--fork", "--mount-proc", "true"]
    return subprocess.run(probe, capture_output=True).returncode == 0
