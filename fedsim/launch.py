"""Running fleets: the server and robot processes of each configuration, stopped whatever happens.

Every process fedsim starts is stopped when its batch ends, fails or is interrupted (children
also get SIGTERM from the kernel if fedsim itself dies: PR_SET_PDEATHSIG), so nothing is left
running. A configuration's results directory holds ``fedsim.json`` (the spec), ``configs/``
(the robot TOMLs), ``server/`` (state and log) and ``agents/<id>/`` (each robot's outputs).

fedsim provisions its fleet as an operator would (SECURITY.md): a token per robot
(``server/tokens/``, issued in the server's state database before it starts) and the initial
model (``server/init.npz``, written by ``fedclient init-model`` from the first robot's file),
which the server loads with ``--initial-model``. Everything stays on 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, replace
from pathlib import Path

from fedserver.process import ServerProcess
from fedsim.fleet import FleetProgress
from fedsim.specs import FleetSpec, robot_args, robot_toml, standin_args, tensorboard_dir

_PR_SET_PDEATHSIG = 1
CHILD_ENV = {"PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class Processes:
    """The children of one batch; all are stopped on exit, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        """Start ``python -m ARGS`` as ``name``, its output to ``log``."""
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                preexec_fn=_die_with_parent,
                env={**os.environ, **CHILD_ENV},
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
            preexec_fn=_die_with_parent,
        )
        try:
            return server.start(timeout=120)
        finally:
            if server.proc is not None:
                self.procs.append(("server", server.proc))

    def stop_all(self, grace: float = 5.0) -> None:
        for _, proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + grace
        for _, proc in self.procs:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@contextmanager
def processes() -> Iterator[Processes]:
    """A group of children stopped on exit; SIGTERM to fedsim raises ``KeyboardInterrupt``."""
    group = Processes()
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt))
    try:
        yield group
    finally:
        group.stop_all()
        signal.signal(signal.SIGTERM, previous)


def _wait_all(
    group: Processes, names: Sequence[str], label: str, progress: FleetProgress | None = None
) -> None:
    """Wait for the named processes, showing the fleet's progress (one line per agent)."""
    pending = {n: p for n, p in group.procs if n in names}
    while pending:
        for name, proc in list(pending.items()):
            code = proc.poll()
            if code is None:
                continue
            del pending[name]
            if code != 0:
                raise RuntimeError(f"{label}: {name} failed with exit code {code}")
            if progress is not None:
                progress.finished(name, label)
            else:
                print(f"[{label}] {name} finished", file=sys.stderr, flush=True)
        if progress is not None:
            progress.poll()
        time.sleep(0.2)


def fleet_progress(batch: Sequence[tuple[FleetSpec, Path]]) -> FleetProgress:
    """The progress display of a batch's agents (``fedsim.fleet``)."""
    progress = FleetProgress()
    for spec, out in batch:
        for aid in spec.agent_ids():
            label = aid if spec.name == "." else f"{spec.name}/{aid}"
            progress.add(aid, out / "agents" / aid, spec.episodes, spec.round_every, label)
    return progress


def provision(spec: FleetSpec, out: Path) -> tuple[Path, dict[str, Path]]:
    """The operator's part: the initial model and a token file (mode 0600) per robot; returns
    the model's path and each agent's token file."""
    from fedserver.auth import CredentialDB

    server = out / "server"
    tokens = server / "tokens"
    tokens.mkdir(parents=True, exist_ok=True)
    db = CredentialDB(server / "state")
    try:
        files = {}
        for aid in spec.agent_ids():
            files[aid] = tokens / f"{aid}.token"
            fd = os.open(files[aid], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as fh:
                fh.write(db.add(aid) + "\n")
    finally:
        db.close()
    config, init = server / "init-model.toml", server / "init.npz"
    # the learner's network depends on the task only: a ros2 fleet's is built on the sim
    sim = (
        spec
        if spec.bridge_type == "sim"
        else replace(spec, bridge_type="sim", bridge={}, standin={})
    )
    config.write_text(robot_toml(sim, 0, out, 0))
    subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "init-model", "--config", str(config), "--out",
         str(init)],
        check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, **CHILD_ENV},
    )  # fmt: skip
    return init, files


def server_args(spec: FleetSpec, state: Path, initial_model: Path | None = None) -> list[str]:
    """The fedserver options of ``spec``'s run (it exits once every robot has left)."""
    args = [
        "--listen", "127.0.0.1:0",
        "--state-dir", str(state),
        "--rounds", str(spec.rounds),
        "--min-clients", str(spec.agents),
        "--round-deadline", "7200",
        "--strategy", spec.strategy,
        "--exit-when-done",
    ]  # fmt: skip
    server_tb = tensorboard_dir(spec, "server")
    if server_tb is not None:
        args += ["--tensorboard", server_tb]
    if initial_model is not None:
        args += ["--initial-model", str(initial_model)]
    for key, value in spec.strategy_params.items():
        args += ["-S", f"{key}={value}"]
    return args


_standins = itertools.count()


def start_standin(
    spec: FleetSpec, index: int, layout: str, out: Path, group: Processes, suffix: str = ""
) -> str | None:
    """With a ``ros2`` fleet, start agent ``index``'s stand-in robot; returns its namespace
    (``None`` for a ``sim`` fleet: the robot builds its own PyBullet world)."""
    if spec.bridge_type != "ros2":
        return None
    namespace = f"/fedsim_{os.getpid()}_{next(_standins)}"
    aid = spec.agent_ids()[index]
    name = f"{aid}-{suffix}-robot" if suffix else f"{aid}-robot"
    group.start(
        name,
        standin_args(spec, layout, spec.agent_seed(index), namespace),
        out / "agents" / aid / f"{name}.log",
    )
    return namespace


def launch(spec: FleetSpec, out: Path, group: Processes) -> list[str]:
    """Start ``spec``'s processes in ``group``; returns the names of the agents to wait for."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "fedsim.json").write_text(json.dumps(asdict(spec), indent=2))
    port = 0
    tokens: dict[str, Path] = {}
    if spec.federated:
        init, tokens = provision(spec, out)
        args = server_args(spec, out / "server" / "state", init)
        port = group.start_server(args, out / "server")
    names = []
    for i, aid in enumerate(spec.agent_ids()):
        config = out / "configs" / f"{aid}.toml"
        config.parent.mkdir(parents=True, exist_ok=True)
        layout = spec.layouts[i % len(spec.layouts)]
        namespace = start_standin(spec, i, layout, out, group)
        config.write_text(
            robot_toml(spec, i, out, port, namespace=namespace, token_file=tokens.get(aid))
        )
        command = "run" if spec.federated else "train"
        group.start(
            aid,
            ["fedsim.robot", command, "--config", str(config), *robot_args(spec, i)],
            out / "agents" / aid / "client.log",
        )
        names.append(aid)
    return names


def evaluate_elsewhere(spec: FleetSpec, out: Path, group: Processes) -> list[str]:
    """Evaluate every agent's final model on ``spec.eval_layout`` (a world none trained on)."""
    if spec.eval_layout is None:
        return []
    names = []
    for i, aid in enumerate(spec.agent_ids()):
        config = out / "configs" / f"{aid}-eval.toml"
        namespace = start_standin(spec, i, spec.eval_layout, out, group, suffix="eval")
        config.write_text(robot_toml(spec, i, out, 0, layout=spec.eval_layout, namespace=namespace))
        name = f"{aid}-eval"
        group.start(
            name,
            [
                "fedclient.cli",
                "eval",
                "--config",
                str(config),
                "--model",
                str(out / "agents" / aid / "model.npz"),
                "--out",
                str(out / "agents" / aid / f"eval-{spec.eval_layout}"),
            ],
            out / "agents" / aid / "eval.log",
        )
        names.append(name)
    return names


def run_specs(batches: Sequence[Sequence[FleetSpec]], root: Path) -> float:
    """Run batches of specs (specs of one batch run concurrently); returns the wall time."""
    root = root.resolve()  # robot files are read from configs/: their paths must be absolute
    started = time.monotonic()
    for batch in batches:
        with processes() as group:
            waits = [(spec, launch(spec, root / spec.name, group)) for spec in batch]
            progress = fleet_progress([(spec, root / spec.name) for spec in batch])
            for spec, names in waits:
                _wait_all(group, names, spec.name, progress)
            progress.close()
            evals = [(spec, evaluate_elsewhere(spec, root / spec.name, group)) for spec in batch]
            for spec, names in evals:
                _wait_all(group, names, spec.name)
            for name, proc in group.procs:  # the servers exit once every agent has left
                if name == "server" and proc.poll() is None:
                    proc.wait(timeout=60)
    return time.monotonic() - started
