"""What a robot's Ray actor does on the node it was placed on (no Ray in here).

:class:`RobotNode` copies the job's input files into a directory of its own on the node
(under the node's temporary directory), starts the job's helpers and command there as its
child processes (exactly the processes the processes backend would start: same ``python -m``
command lines, same relative paths), and answers fedsim's calls: new log bytes and whether
the outputs changed (:meth:`RobotNode.poll`), the outputs themselves
(:meth:`RobotNode.outputs`), :meth:`RobotNode.stop` and :meth:`RobotNode.close` (which also
removes the directory).

A dead actor is a lost machine: its children get SIGKILL from the kernel when the actor's
process dies (PR_SET_PDEATHSIG), so it leaves no robot behind and the robot's checkpoint is
the last one it completed. A replacement actor on the same node adopts the directory of the
one that died (the robot resumes from its checkpoint there); on another node it starts from
the copy of the outputs fedsim last fetched.
"""

from __future__ import annotations

import functools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO

from fedsim.backends.base import Command, Job
from fedsim.backends.processes import CHILD_ENV, die_with_parent, stop
from fedsim.backends.transfer import pack, stamp, unpack

ACTOR_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
"""Set in every robot actor and its children: a robot and its stand-in share a node, and
ROS 2 discovery never leaves it."""
LOG_CHUNK = 1 << 20
"""At most this many bytes of one log per poll."""
LEFTOVER_WAIT = 10.0

Polled = tuple[int | None, dict[str, bytes], str]
"""The command's exit code (``None`` while it runs), new bytes of each log, the outputs'
stamp."""


def _leftovers(workdir: Path) -> list[int]:
    """PIDs of processes (of an actor that died) still working in ``workdir``."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cwd = Path(os.readlink(proc / "cwd"))
        except OSError:
            continue
        if cwd == workdir or workdir in cwd.parents:
            found.append(int(proc.name))
    return found


def _reap(workdir: Path) -> None:
    """Wait (bounded) for an earlier attempt's processes in ``workdir`` to end; kill the
    rest (they got SIGTERM when their actor died)."""
    deadline = time.monotonic() + LEFTOVER_WAIT
    while _leftovers(workdir) and time.monotonic() < deadline:
        time.sleep(0.1)
    for pid in _leftovers(workdir):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            continue


class RobotNode:
    """The body of a robot's Ray actor (see the module docstring)."""

    def __init__(self, job: Job) -> None:
        os.environ.update(ACTOR_ENV)
        self.job = job
        self.workdir: Path | None = None
        self.command: subprocess.Popen[bytes] | None = None
        self.helpers: list[subprocess.Popen[bytes]] = []

    def node_id(self) -> str:
        """The node this runs on (the Ray actor says)."""
        return ""

    def start(
        self, inputs: bytes, outputs: bytes, previous: tuple[str, str] | None = None
    ) -> dict[str, object]:
        """Stage the job and start it: ``inputs`` (a :func:`pack` of its input files) and,
        unless ``previous`` (the node and directory of an attempt that died) is this node and
        its directory is adopted, ``outputs`` (fedsim's copy of what it wrote). Returns
        where it runs."""
        node, directory = previous or ("", "")
        adopted = bool(directory) and node == self.node_id() and Path(directory).is_dir()
        if adopted:
            self.workdir = Path(directory)
            _reap(self.workdir)
        else:
            self.workdir = Path(tempfile.mkdtemp(prefix=f"fedsim-{self.job.name}-"))
            unpack(outputs, self.workdir)
        unpack(inputs, self.workdir)
        self.helpers = [self._spawn(h) for h in self.job.helpers]
        self.command = self._spawn(self.job.command)
        return {"workdir": str(self.workdir), "adopted": adopted, "pid": os.getpid()}

    def _spawn(self, command: Command) -> subprocess.Popen[bytes]:
        if self.workdir is None:
            raise RuntimeError("the job is not staged")
        log = self.workdir / command.log
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as fh:  # an adopted directory's logs go on
            return subprocess.Popen(
                [sys.executable, "-m", *command.args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=self.workdir,
                preexec_fn=functools.partial(die_with_parent, signal.SIGKILL),
                env={**os.environ, **CHILD_ENV, **ACTOR_ENV, **self.job.env},
            )

    def poll(self, offsets: Mapping[str, int]) -> Polled:
        """The command's exit code, each log's bytes from its offset in ``offsets``, and
        the outputs' stamp; the helpers are stopped once the command has exited."""
        if self.workdir is None or self.command is None:
            raise RuntimeError("the job was not started")
        code = self.command.poll()
        if code is not None and self.helpers:
            stop(self.helpers)
            self.helpers = []
        chunks = {}
        for log in self.job.logs:
            offset = offsets.get(log, 0)
            try:
                with open(self.workdir / log, "rb") as fh:
                    chunks[log] = _read_from(fh, offset)
            except FileNotFoundError:
                chunks[log] = b""
        return code, chunks, stamp(self.workdir, self.job.outputs, exclude=self.job.logs)

    def outputs(self) -> bytes:
        """A :func:`pack` of what the job wrote (its logs travel through :meth:`poll`)."""
        if self.workdir is None:
            return b""
        return pack(self.workdir, self.job.outputs, exclude=self.job.logs)

    def stop(self, grace: float = 5.0) -> None:
        """Stop the command and its helpers (SIGTERM, SIGKILL after ``grace`` seconds); a
        :meth:`poll` still gives the logs' last bytes and the exit code."""
        stop([p for p in (self.command, *self.helpers) if p is not None], grace)
        self.helpers = []

    def close(self) -> None:
        """Stop everything and remove the job's directory."""
        self.stop()
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self.workdir = None


def _read_from(fh: IO[bytes], offset: int) -> bytes:
    fh.seek(offset)
    return fh.read(LOG_CHUNK)
