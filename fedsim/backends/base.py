"""What a backend runs (a :class:`Job`) and what it must do with it (:class:`Backend`).

A job is one robot's unit of work, described so that any machine can run it: a command
(``python -m ARGS``, run in the configuration's run directory, every path in it relative to
that directory), the helper processes it needs on the same machine (a ``ros2`` robot's
stand-in), the files it reads (``inputs``) and the directories it writes (``outputs``), both
relative to the run directory, and extra environment variables. Whatever else a robot needs
(a credential, an initial model, a log directory) is one more input, output or option: a
backend never needs to know what the files are.

A backend only says how a job is started, watched and stopped: the processes backend runs it
as child processes of fedsim in the run directory itself; the Ray backend runs it in an actor
placed anywhere on a cluster, in a copy of the files it needs, and brings its logs and
outputs back.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True, kw_only=True)
class Command:
    """``python -m ARGS`` with its output (stdout and stderr) to ``log``."""

    args: tuple[str, ...]
    log: str
    """The log file, relative to the run directory."""


@dataclass(frozen=True, kw_only=True)
class Job:
    """One robot's unit of work (see the module docstring)."""

    label: str
    """The configuration it belongs to (progress lines say ``[label] name finished``)."""
    name: str
    """Unique within its configuration: ``agent-1``, ``agent-1-eval``."""
    run_dir: Path
    """fedsim's copy of the configuration's directory (absolute)."""
    command: Command
    helpers: tuple[Command, ...] = ()
    """Started first, on the same machine; stopped once ``command`` has exited."""
    inputs: tuple[str, ...] = ()
    """Files the job reads, relative to ``run_dir``."""
    outputs: tuple[str, ...] = ()
    """Directories the job writes, relative to ``run_dir`` (its logs may lie inside)."""
    env: Mapping[str, str] = field(default_factory=dict)
    mirrors: tuple[tuple[str, str], ...] = ()
    """(a directory among ``outputs``, an absolute directory on fedsim's machine): fedsim
    copies the first into the second as the outputs come back and once the job has ended
    (``fedsim.backends.transfer.mirror``: files that only grow, such as TensorBoard's)."""

    @property
    def logs(self) -> tuple[str, ...]:
        """Every log the job writes: the command's, then its helpers'."""
        return (self.command.log, *(h.log for h in self.helpers))


class Started:
    """A job a backend has started."""

    def __init__(self, job: Job) -> None:
        self.job = job


class Backend(ABC):
    """How jobs are started, watched and stopped (see the module docstring)."""

    server_host = "127.0.0.1"
    """The address the robots reach fedsim's machine at (the federation server binds it)."""
    tls = False
    """Whether the robots reach the server over a network: fedsim then gives it a
    certificate for ``server_host`` and the robots the CA to check it (``fedsim.provision``)."""
    in_place = True
    """Whether jobs run in fedsim's run directory itself, on this machine (a path outside
    the run directory then reaches the same file); else in a copy of it, elsewhere."""
    restarts = False
    """Whether a robot may be started again after a failure of its machine, even once it
    has left the federation (then its server runs until every robot's job has ended)."""

    def capacity(self) -> int | None:
        """How many robots it can run at a time (None: no opinion; fedsim keeps its batches,
        sized for the cores of one machine)."""
        return None

    def prepare(self, robots: int) -> None:  # noqa: B027 - optional hook
        """A batch is about to run ``robots`` jobs at a time; raise ``RuntimeError`` if it
        cannot (a cluster too small for a synchronous fleet would wait forever)."""

    @abstractmethod
    def start(self, job: Job) -> Started:
        """Start ``job`` (its helpers first)."""

    @abstractmethod
    def poll(self, started: Sequence[Started]) -> list[int | None]:
        """The exit code of each job's command (``None`` while it runs). A job whose machine
        failed is restarted or reported with ``RuntimeError``; this never blocks for long."""

    @abstractmethod
    def stop_all(self) -> None:
        """Stop every job still running (bounded in time); the backend stays usable."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release what the backend holds (a Ray instance it started)."""
