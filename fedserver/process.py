"""Running ``fedserver`` as a child process: start it, learn the port it bound, stop it.

The server writes the port it bound to ``--port-file`` (atomically) once it serves, so a parent
can start it on ``127.0.0.1:0`` and wait for the file. ``fedsim`` runs its fleets' servers this
way, and the tests that kill and restart a server do too. Only the standard library is used.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path


class ServerProcess:
    """``fedserver`` with ``args`` (``--port-file`` is added) as a child process.

    Its output is appended to ``log``. ``preexec_fn`` runs in the child before the server
    starts (``fedsim`` makes the child die with its parent there); ``wrap`` is a command the
    server runs under.
    """

    def __init__(
        self,
        args: Sequence[str],
        *,
        log: Path,
        port_file: Path,
        cwd: Path | None = None,
        env: Mapping[str, str] | None = None,
        preexec_fn: Callable[[], None] | None = None,
        wrap: Sequence[str] = (),
    ) -> None:
        self.args = list(args)
        self.wrap = list(wrap)
        """A command the server runs under (e.g. ``unshare -m ...``), empty for none."""
        self.log = log
        self.port_file = port_file
        self.cwd = cwd
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.preexec_fn = preexec_fn
        self.proc: subprocess.Popen[bytes] | None = None
        self.port = 0

    def start(self, timeout: float = 60.0) -> int:
        """Start the server and wait until it serves; returns its port.

        Raises ``RuntimeError`` (naming the log) if it exits first or is not serving within
        ``timeout`` seconds (then it is killed).
        """
        self.port_file.unlink(missing_ok=True)
        self.log.parent.mkdir(parents=True, exist_ok=True)
        command = [*self.wrap, sys.executable, "-m", "fedserver.cli", *self.args]
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(
                [*command, "--port-file", str(self.port_file)],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=self.cwd,
                env=self.env,
                preexec_fn=self.preexec_fn,
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.port_file.exists():
                self.port = int(self.port_file.read_text())
                return self.port
            if self.proc.poll() is not None:
                raise RuntimeError(f"fedserver exited ({self.proc.returncode}); see {self.log}")
            time.sleep(0.05)
        self.kill()
        raise RuntimeError(f"fedserver did not start within {timeout} s; see {self.log}")

    @property
    def target(self) -> str:
        """``127.0.0.1:PORT`` of the running server."""
        return f"127.0.0.1:{self.port}"

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a crash) and reap it."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait(timeout=10)

    def terminate(self, timeout: float = 15.0) -> int:
        """SIGTERM (a graceful stop); returns the exit code."""
        if self.proc is None:
            raise RuntimeError("fedserver was not started")
        self.proc.terminate()
        return self.proc.wait(timeout=timeout)
