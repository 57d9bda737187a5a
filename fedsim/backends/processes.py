"""The processes backend (the default): every job as child processes of fedsim on this machine.

A job runs in its run directory itself (nothing to copy). Every child is stopped when its
batch ends, fails or is interrupted, and also gets SIGTERM from the kernel if fedsim itself
dies (PR_SET_PDEATHSIG), so nothing is left running. fedsim's federation servers are
children of the same kind (:class:`Processes`), whichever backend runs the robots.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from fedserver.process import ServerProcess
from fedsim.backends.base import Backend, Job, Started

_PR_SET_PDEATHSIG = 1
CHILD_ENV = {"PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
_PRCTL = ctypes.CDLL("libc.so.6", use_errno=True).prctl
"""Resolved here, in the parent: loading a library in a child forked from a process with
threads can deadlock or abort it (the loader's and malloc's locks are copied held)."""


def die_with_parent(sig: int = signal.SIGTERM) -> None:  # pragma: no cover - in the child
    """In a child before exec: signal ``sig`` when the thread that started it dies."""
    with contextlib.suppress(OSError):
        _PRCTL(_PR_SET_PDEATHSIG, sig)


def stop(procs: Sequence[subprocess.Popen[bytes]], grace: float = 5.0) -> None:
    """SIGTERM each process still running, SIGKILL those not gone ``grace`` seconds later."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    deadline = time.monotonic() + grace
    for proc in procs:
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Processes:
    """A group of children; :meth:`stop_all` stops them all, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(
        self,
        name: str,
        args: Sequence[str],
        log: Path,
        *,
        cwd: Path | None = None,
        env: Mapping[str, str] | None = None,
    ) -> subprocess.Popen[bytes]:
        """Start ``python -m ARGS`` as ``name`` in ``cwd``, its output to ``log``."""
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=cwd,
                preexec_fn=die_with_parent,
                env={**os.environ, **CHILD_ENV, **(env or {})},
            )
        self.procs.append((name, proc))
        return proc

    def start_server(self, args: list[str], directory: Path) -> int:
        """Start a fedserver in ``directory`` (its log and port file there); returns its port."""
        log = directory / "server.log"
        log.unlink(missing_ok=True)
        server = ServerProcess(
            args,
            log=log,
            port_file=directory / "port",
            env=CHILD_ENV,
            preexec_fn=die_with_parent,
        )
        try:
            return server.start(timeout=120)
        finally:
            if server.proc is not None:
                self.procs.append(("server", server.proc))

    def stop_all(self, grace: float = 5.0) -> None:
        stop([proc for _, proc in self.procs], grace)


class _Running(Started):
    def __init__(
        self,
        job: Job,
        command: subprocess.Popen[bytes],
        helpers: list[subprocess.Popen[bytes]],
    ) -> None:
        super().__init__(job)
        self.command = command
        self.helpers = helpers


def _running(started: Started) -> _Running:
    if not isinstance(started, _Running):
        raise TypeError(f"{started.job.name} was not started by the processes backend")
    return started


class ProcessBackend(Backend):
    """Jobs as child processes of fedsim, in their run directories (the module docstring)."""

    def __init__(self) -> None:
        self.group = Processes()

    def start(self, job: Job) -> Started:
        def run(name: str, args: Sequence[str], log: str) -> subprocess.Popen[bytes]:
            return self.group.start(name, args, job.run_dir / log, cwd=job.run_dir, env=job.env)

        helpers = [run(f"{job.name}-helper", h.args, h.log) for h in job.helpers]
        return _Running(job, run(job.name, job.command.args, job.command.log), helpers)

    def poll(self, started: Sequence[Started]) -> list[int | None]:
        codes = []
        for running in map(_running, started):
            code = running.command.poll()
            if code is not None and running.helpers:
                stop(running.helpers)
                running.helpers = []
            codes.append(code)
        return codes

    def stop_all(self) -> None:
        self.group.stop_all()
        self.group = Processes()
