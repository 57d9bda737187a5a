"""Running fleets: each configuration's files, its server and its robots' jobs, on a backend.

What a run is lives here, whichever backend runs the robots (``fedsim.backends``): a
configuration's results directory holds ``fedsim.json`` (the spec), ``configs/`` (the robot
TOMLs), ``server/`` (state, log and what fedsim provisioned: ``fedsim.provision``) and
``agents/<id>/`` (each robot's outputs and logs). The federation server runs where fedsim
runs, as its child process, bound to the address the backend says the robots reach this
machine at (with TLS when that is a network: the Ray backend); each robot is a
:class:`~fedsim.backends.Job` (``python -m fedsim.robot``, its stand-in with ``--bridge ros2``,
the files it reads, its credentials included, and the directories it writes) that the
backend starts, watches and stops.

Every path a robot is given is relative (to the run directory on its command line, to its
TOML in the TOML), so a job runs the same in the results directory itself or in a copy of it
on another machine; the one exception is ``--tensorboard``'s directory on a backend that runs
jobs in place (processes), which the robots write straight into (elsewhere they write it
among their outputs and fedsim copies it there: :func:`robot_tensorboard`). While the robots
run, fedsim shows the fleet's progress from the progress file each writes among its outputs
(``fedsim.fleet``). Everything fedsim starts is stopped when its batch ends, fails or is
interrupted.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path

from fedsim.backends import Backend, Command, Job, Started
from fedsim.backends.processes import ProcessBackend, Processes
from fedsim.backends.transfer import mirror
from fedsim.fleet import FleetProgress
from fedsim.provision import Provisioned, provision
from fedsim.specs import (
    FleetSpec,
    host_port,
    robot_args,
    robot_toml,
    standin_args,
    tensorboard_dir,
)

RUN_DIR_FROM_CONFIGS = Path("..")
"""The run directory as the robot files in ``configs/`` name it."""
POLL_PERIOD = 0.2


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


def wait_all(
    backend: Backend, started: Sequence[Started], progress: FleetProgress | None = None
) -> None:
    """Wait for the jobs, showing the fleet's ``progress`` (else one line per finished job)
    and copying each job's :attr:`~fedsim.backends.Job.mirrors` as its outputs come back;
    the first failure raises ``RuntimeError``."""
    pending = list(started)
    while pending:
        for running, code in zip(list(pending), backend.poll(pending), strict=True):
            if code is None:
                continue
            pending.remove(running)
            job = running.job
            if code != 0:
                raise RuntimeError(f"{job.label}: {job.name} failed with exit code {code}")
            _mirror(job)
            if progress is not None:
                progress.finished(job.name, job.label)
            else:
                print(f"[{job.label}] {job.name} finished", file=sys.stderr, flush=True)
        for running in pending:
            _mirror(running.job)
        if progress is not None:
            progress.poll()
        if pending:
            time.sleep(POLL_PERIOD)


def _mirror(job: Job) -> None:
    for source, target in job.mirrors:
        mirror(job.run_dir / source, Path(target))


def fleet_progress(batch: Sequence[tuple[FleetSpec, Path]]) -> FleetProgress:
    """The progress display of a batch's agents (``fedsim.fleet``), from the progress file
    each robot writes among its outputs (on Ray: as its outputs come back)."""
    progress = FleetProgress()
    for spec, out in batch:
        for aid in spec.agent_ids():
            label = aid if spec.name == "." else f"{spec.name}/{aid}"
            progress.add(
                aid, out / "agents" / aid, spec.episodes, spec.round_every, label, spec.name
            )
    return progress


def server_args(
    spec: FleetSpec,
    state: Path,
    host: str = "127.0.0.1",
    provisioned: Sequence[str] = (),
) -> list[str]:
    """The fedserver options of ``spec``'s run (fedsim stops the server once every robot's
    job has ended: a robot that starts late, or is restarted, still finds it, even after
    the run completed); ``provisioned``: the options of what fedsim provisioned (the initial
    model, TLS). The server runs where fedsim runs: its TensorBoard directory is
    ``--tensorboard``'s own."""
    args = [
        "--listen", host_port(host, 0),
        "--state-dir", str(state),
        "--rounds", str(spec.rounds),
        "--min-clients", str(spec.round_size),
        "--round-deadline", "7200",
        "--strategy", spec.strategy,
    ]  # fmt: skip
    args += provisioned
    server_tb = tensorboard_dir(spec, "server")
    if server_tb is not None:
        args += ["--tensorboard", server_tb]
    for key, value in spec.strategy_params.items():
        args += ["-S", f"{key}={value}"]
    if spec.sample is not None:
        args += ["--sample", str(spec.sample), "--sample-seed", str(spec.seed)]
    return args


_standins = itertools.count()


def standin(
    spec: FleetSpec, index: int, layout: str, suffix: str = ""
) -> tuple[str | None, tuple[Command, ...]]:
    """With a ``ros2`` fleet, agent ``index``'s stand-in robot: its namespace and command
    (``None`` and none for a ``sim`` fleet: the robot builds its own PyBullet world)."""
    if spec.bridge_type != "ros2":
        return None, ()
    namespace = f"/fedsim_{os.getpid()}_{next(_standins)}"
    aid = spec.agent_ids()[index]
    name = f"{aid}-{suffix}-robot" if suffix else f"{aid}-robot"
    args = standin_args(spec, layout, spec.agent_seed(index), namespace)
    return namespace, (Command(args=tuple(args), log=f"agents/{aid}/{name}.log"),)


def robot_job(
    spec: FleetSpec,
    index: int,
    out: Path,
    host: str,
    port: int,
    fleet: Provisioned | None = None,
    in_place: bool = True,
) -> Job:
    """Agent ``index``'s robot: writes its file ``configs/<id>.toml`` and returns its job
    (``fleet``: its credentials, for a federated run; ``in_place``: the backend runs it in
    ``out`` itself, see :func:`robot_tensorboard`)."""
    aid = spec.agent_ids()[index]
    layout = spec.layouts[index % len(spec.layouts)]
    namespace, helpers = standin(spec, index, layout)
    config = f"configs/{aid}.toml"
    credentials = fleet.credentials[aid] if fleet else None
    board, mirrors = robot_tensorboard(spec, aid, in_place)
    text = robot_toml(
        spec, index, RUN_DIR_FROM_CONFIGS, port, namespace=namespace, host=host,
        credentials=credentials, tensorboard=board,
    )  # fmt: skip
    _write(out / config, text)
    args = ("fedsim.robot", "run" if spec.federated else "train", "--config", config)
    return Job(
        label=spec.name,
        name=aid,
        run_dir=out,
        command=Command(args=(*args, *robot_args(spec, index)), log=f"agents/{aid}/client.log"),
        helpers=helpers,
        inputs=(config, *(fleet.files[aid] if fleet else ())),
        outputs=(f"agents/{aid}",),
        mirrors=mirrors,
    )


def robot_tensorboard(
    spec: FleetSpec, aid: str, in_place: bool
) -> tuple[str | None, tuple[tuple[str, str], ...]]:
    """Where agent ``aid`` writes its TensorBoard scalars (its file's ``[robot]
    tensorboard``) and what fedsim copies where: with a backend that runs it ``in_place``,
    straight into ``--tensorboard``'s directory (:func:`~fedsim.specs.tensorboard_dir`), on
    another (a Ray node) into ``agents/<id>/tensorboard`` among its outputs, which fedsim
    copies into that directory as they come back (None, (): no ``--tensorboard``)."""
    board = tensorboard_dir(spec, aid)
    if board is None or in_place:
        return board, ()
    among_outputs = f"agents/{aid}/tensorboard"
    return str(RUN_DIR_FROM_CONFIGS / among_outputs), ((among_outputs, board),)


def eval_job(spec: FleetSpec, index: int, out: Path, layout: str) -> Job:
    """Agent ``index``'s evaluation of its final model on ``layout`` (a world none trained
    on): writes its file ``configs/<id>-eval.toml`` and returns its job."""
    aid = spec.agent_ids()[index]
    namespace, helpers = standin(spec, index, layout, suffix="eval")
    config, model, results = (
        f"configs/{aid}-eval.toml",
        f"agents/{aid}/model.npz",
        f"agents/{aid}/eval-{layout}",
    )
    _write(out / config, robot_toml(spec, index, RUN_DIR_FROM_CONFIGS, 0, layout, namespace))
    args = ("fedclient.cli", "eval", "--config", config, "--model", model, "--out", results)
    return Job(
        label=spec.name,
        name=f"{aid}-eval",
        run_dir=out,
        command=Command(args=args, log=f"agents/{aid}/eval.log"),
        helpers=helpers,
        inputs=(config, model),
        outputs=(results,),
    )


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def launch(spec: FleetSpec, out: Path, servers: Processes, backend: Backend) -> list[Started]:
    """Start ``spec``'s server (in ``servers``) and robots (on ``backend``)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "fedsim.json").write_text(json.dumps(asdict(spec), indent=2))
    host, port = backend.server_host, 0
    fleet = None
    if spec.federated:
        tls_host = host if backend.tls else None
        fleet = provision(spec, out, tls_host)
        state = out / "server" / "state"
        args = server_args(spec, state, host, fleet.server_args)
        port = servers.start_server(args, out / "server")
    return [
        backend.start(robot_job(spec, i, out, host, port, fleet, backend.in_place))
        for i in range(spec.agents)
    ]


def evaluate_elsewhere(spec: FleetSpec, out: Path, backend: Backend) -> list[Started]:
    """Evaluate every agent's final model on ``spec.eval_layout``, if it names one."""
    if spec.eval_layout is None:
        return []
    return [backend.start(eval_job(spec, i, out, spec.eval_layout)) for i in range(spec.agents)]


def run_batch(batch: Sequence[FleetSpec], root: Path, servers: Processes, backend: Backend) -> None:
    """Run the specs of one batch side by side: robots, then evaluations elsewhere."""
    backend.prepare(sum(spec.agents for spec in batch))
    runs = [(spec, root / spec.name) for spec in batch]
    robots = [s for spec, out in runs for s in launch(spec, out, servers, backend)]
    progress = fleet_progress(runs)
    try:
        wait_all(backend, robots, progress)
    finally:
        progress.close()
    wait_all(backend, [s for spec, out in runs for s in evaluate_elsewhere(spec, out, backend)])
    for name, proc in servers.procs:
        if name == "server" and proc.poll() is None:
            proc.terminate()  # (every robot's job has ended)
            proc.wait(timeout=60)


def merge_batches(
    batches: Sequence[Sequence[FleetSpec]], capacity: int | None
) -> list[list[FleetSpec]]:
    """Consecutive batches joined while their robots fit in ``capacity`` (robots at a time;
    None: the batches as they are). A batch larger than ``capacity`` stays as it is."""
    merged: list[list[FleetSpec]] = []
    for batch in batches:
        together = sum(spec.agents for spec in [*(merged[-1] if merged else []), *batch])
        if merged and capacity is not None and together <= capacity:
            merged[-1] += batch
        else:
            merged.append(list(batch))
    return merged


def run_specs(
    batches: Sequence[Sequence[FleetSpec]], root: Path, backend: Backend | None = None
) -> float:
    """Run batches of specs (specs of one batch run concurrently; consecutive batches too,
    as far as the backend has room for their robots); returns the wall time."""
    root = root.resolve()
    backend = backend or ProcessBackend()
    started = time.monotonic()
    for batch in merge_batches(batches, backend.capacity()):
        with processes() as servers:
            try:
                run_batch(batch, root, servers, backend)
            finally:
                backend.stop_all()
    return time.monotonic() - started
