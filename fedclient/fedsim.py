"""``fedsim``: a whole fleet on this machine — a fedserver and N fedclient processes on loopback.

    fedsim --agents 3 --episodes 800 --round-every 200 --eval-episodes 200 --out runs/demo
    fedsim paper --out runs/paper          # the paper's protocol: 1 local, 2 and 3 federated
    fedsim report runs/paper               # (re)write the report of a results directory

Each agent gets its own PyBullet world (``--layouts``), seed, speed (``--speeds``), optional
straggler delay (``--delays``) or Byzantine behaviour (``--malicious K --attack KIND``). Every
process fedsim starts is stopped when it ends, fails or is interrupted (children also get
SIGTERM from the kernel if fedsim itself dies: PR_SET_PDEATHSIG), so nothing is left running.

A results directory holds ``fedsim.json`` (the arguments), ``configs/`` (the robot TOMLs),
``server/`` (state and log), ``agents/<id>/`` (the fedclient outputs and log), and, once the
report is written, ``summary.json``, ``report.md`` and ``figures/``.

fedsim provisions its fleet as an operator would (SECURITY.md): a token per robot
(``server/tokens/``, issued in the server's state database) and the initial model
(``server/init.npz``, written by ``fedclient init-model`` from the first robot's file), which
the server loads with ``--initial-model``. Everything stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

_PR_SET_PDEATHSIG = 1

TUNED_TASK: dict[str, Any] = {"goal_reward": 10.0}
"""fedsim's task settings unless ``--paper-reward``. The paper's +1 goal is worth no more than
hovering near the target for +0.1 a step (0.1 / (1 - gamma) >= 1 for gamma >= 0.9), so greedy
policies learn to hover; a +10 goal makes reaching it the better plan (measured: 93% greedy
success for one agent in 800 episodes, against 60-67% with the paper's reward)."""
TUNED_LEARNER: dict[str, Any] = {"gamma": 0.95}
"""fedsim's learner settings unless ``--paper-reward`` (which uses the paper's gamma 0.9)."""
PAPER_LEARNER: dict[str, Any] = {"gamma": 0.9}


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass(frozen=True, kw_only=True)
class FleetSpec:
    """One federated (or, with ``federated=False``, local-only) configuration to run."""

    name: str
    group: str = ""
    """Configurations that differ only by seed share a group (the report pools them)."""
    agents: int = 3
    episodes: int = 800
    round_every: int = 200
    eval_episodes: int = 200
    eval_max_steps: int = 200
    strategy: str = "fedavg"
    strategy_params: dict[str, str] = field(default_factory=dict)
    federated: bool = True
    layouts: tuple[str, ...] = ("default",)
    eval_layout: str | None = None
    seed: int = 0
    delays: tuple[float, ...] = (0.0,)
    speeds: tuple[float, ...] = (1.0,)
    """Per-agent factors on the robot's forward and turn speeds (cycled over agents): a
    fleet of faster and slower bases."""
    malicious: int = 0
    attack: str = "sign_flip"
    learner: dict[str, Any] = field(default_factory=dict)
    task: dict[str, Any] = field(default_factory=dict)
    bridge: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("agents", "episodes", "round_every", "eval_episodes", "eval_max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if self.federated and self.episodes % self.round_every:
            raise ValueError(
                f"--episodes ({self.episodes}) must be a multiple of --round-every "
                f"({self.round_every})"
            )
        if any(not s > 0 for s in self.speeds):
            raise ValueError(f"--speeds must all be > 0, got {list(self.speeds)}")
        if any(not d >= 0 for d in self.delays):
            raise ValueError(f"--delays must all be >= 0, got {list(self.delays)}")
        if not 0 <= self.malicious <= self.agents:
            raise ValueError(f"--malicious must be in 0..{self.agents}, got {self.malicious}")

    @property
    def rounds(self) -> int:
        return self.episodes // self.round_every

    def agent_ids(self) -> list[str]:
        return [f"agent-{i + 1}" for i in range(self.agents)]


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def _section(name: str, values: dict[str, Any]) -> str:
    return f"[{name}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in values.items())


def robot_toml(
    spec: FleetSpec,
    index: int,
    out: Path,
    port: int,
    layout: str | None = None,
    token_file: Path | None = None,
) -> str:
    """The robot file of agent ``index`` (0-based) of ``spec``."""
    aid = spec.agent_ids()[index]
    seed = spec.seed * 1000 + index + 1
    malicious = index >= spec.agents - spec.malicious
    robot = {
        "id": aid,
        "seed": seed,
        "out": str(out / "agents" / aid),
        "episode_delay": spec.delays[index % len(spec.delays)],
        "attack": spec.attack if malicious else "none",
    }
    train = {
        "episodes": spec.episodes,
        "episodes_per_round": spec.round_every,
        "eval_episodes": spec.eval_episodes,
        "eval_max_steps": spec.eval_max_steps,
    }
    bridge = {
        "type": "sim",
        "layout": layout or spec.layouts[index % len(spec.layouts)],
        "layout_seed": seed,
        **spec.bridge,
    }
    task = dict(spec.task)
    speed = spec.speeds[index % len(spec.speeds)]
    if speed != 1.0:
        from fedclient.task import NavigationConfig

        default = NavigationConfig()
        for key in ("forward_speed", "turn_speed"):
            task[key] = float(task.get(key, getattr(default, key))) * speed
    return "\n".join(
        [
            _section("robot", robot),
            _section(
                "server",
                {"address": f"127.0.0.1:{port}"}
                | ({"token_file": str(token_file)} if token_file else {}),
            ),
            _section("train", train),
            _section("learner", {"seed": seed, **spec.learner}),
            _section("task", task),
            _section("bridge", bridge),
        ]
    )


class Processes:
    """The children of one run; all are stopped on exit, whatever happened."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, args: list[str], log: Path) -> subprocess.Popen[bytes]:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "wb") as fh:
            proc = subprocess.Popen(
                [sys.executable, "-m", *args],
                stdout=fh,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                preexec_fn=_die_with_parent,
                env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"},
            )
        self.procs.append((name, proc))
        return proc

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
    group = Processes()
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt))
    try:
        yield group
    finally:
        group.stop_all()
        signal.signal(signal.SIGTERM, previous)


def _wait_port(port_file: Path, proc: subprocess.Popen[bytes], log: Path) -> int:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if port_file.exists():
            return int(port_file.read_text())
        if proc.poll() is not None:
            raise RuntimeError(f"fedserver exited ({proc.returncode}); see {log}")
        time.sleep(0.05)
    raise RuntimeError(f"fedserver did not start within 120 s; see {log}")


def _wait_all(group: Processes, names: Sequence[str], label: str) -> None:
    """Wait for the named processes, printing one progress line per finished agent."""
    pending = {n: p for n, p in group.procs if n in names}
    while pending:
        for name, proc in list(pending.items()):
            code = proc.poll()
            if code is None:
                continue
            del pending[name]
            if code != 0:
                raise RuntimeError(f"{label}: {name} failed with exit code {code}")
            print(f"[{label}] {name} finished", file=sys.stderr, flush=True)
        time.sleep(0.2)


def provision(spec: FleetSpec, out: Path) -> tuple[Path, dict[str, Path]]:
    """The operator's part: the initial model and a token file per robot (see the module
    docstring); returns the model's path and each agent's token file."""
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
    config.write_text(robot_toml(spec, 0, out, 0))
    subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "init-model", "--config", str(config), "--out",
         str(init)],
        check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    return init, files


def launch(spec: FleetSpec, out: Path, group: Processes) -> list[str]:
    """Start ``spec``'s processes in ``group``; returns the names of the agents to wait for."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "fedsim.json").write_text(json.dumps(asdict(spec), indent=2))
    port = 0
    tokens: dict[str, Path] = {}
    if spec.federated:
        init, tokens = provision(spec, out)
        port_file = out / "server" / "port"
        port_file.unlink(missing_ok=True)
        args = [
            "fedserver.cli",
            "--listen",
            "127.0.0.1:0",
            "--port-file",
            str(port_file),
            "--state-dir",
            str(out / "server" / "state"),
            "--rounds",
            str(spec.rounds),
            "--min-clients",
            str(spec.agents),
            "--round-deadline",
            "7200",
            "--strategy",
            spec.strategy,
            "--exit-when-done",
            "--initial-model",
            str(init),
        ]
        for key, value in spec.strategy_params.items():
            args += ["-S", f"{key}={value}"]
        log = out / "server" / "server.log"
        server = group.start("server", args, log)
        port = _wait_port(port_file, server, log)
    names = []
    for i, aid in enumerate(spec.agent_ids()):
        config = out / "configs" / f"{aid}.toml"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text(robot_toml(spec, i, out, port, token_file=tokens.get(aid)))
        command = "run" if spec.federated else "train"
        group.start(
            aid,
            ["fedclient.cli", command, "--config", str(config)],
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
        config.write_text(robot_toml(spec, i, out, 0, layout=spec.eval_layout))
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
            for spec, names in waits:
                _wait_all(group, names, spec.name)
            evals = [(spec, evaluate_elsewhere(spec, root / spec.name, group)) for spec in batch]
            for spec, names in evals:
                _wait_all(group, names, spec.name)
            for _, proc in group.procs:  # the servers exit once every agent has left
                if proc.poll() is None:
                    proc.wait(timeout=60)
    return time.monotonic() - started


def paper_specs(args: argparse.Namespace) -> list[list[FleetSpec]]:
    """The paper's protocol: a local 1-agent base case, then 2 and 3 agents with FedAvg,
    repeated for ``--seeds`` seeds.

    The base case and the 2-agent fleet run side by side (3 processes), then the 3-agent
    fleet: on 2 cores that keeps both busy without oversubscribing them much."""
    batches: list[list[FleetSpec]] = []
    for seed in range(args.seed, args.seed + args.seeds):
        common = {**_common(args), "seed": seed}
        prefix = f"seed-{seed}/" if args.seeds > 1 else ""
        groups = [
            ("1-agent-local", 1, False),
            ("2-agents-fedavg", 2, True),
            ("3-agents-fedavg", 3, True),
        ]
        specs = [
            FleetSpec(name=prefix + g, group=g, agents=n, federated=fed, **common)
            for g, n, fed in groups
        ]
        batches += [specs[:2], specs[2:]]
    return batches


def _parse_kv(items: Sequence[str], flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = raw
    return out


def _floats(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} expects comma-separated numbers, got {text!r}") from None


def _common(args: argparse.Namespace) -> dict[str, Any]:
    task = {} if args.paper_reward else dict(TUNED_TASK)
    learner = dict(PAPER_LEARNER if args.paper_reward else TUNED_LEARNER)
    task.update(_parse_kv(args.task, "--task"))
    learner.update(_parse_kv(args.learner, "--learner"))
    return {
        "episodes": args.episodes,
        "round_every": args.round_every,
        "eval_episodes": args.eval_episodes,
        "eval_max_steps": args.eval_max_steps,
        "seed": args.seed,
        "learner": learner,
        "task": task,
        "bridge": _parse_kv(args.bridge, "--bridge"),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedsim", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="results directory")
    p.add_argument("--episodes", type=int, default=800, help="training episodes per agent")
    p.add_argument("--round-every", type=int, default=200, help="episodes per federation round")
    p.add_argument("--eval-episodes", type=int, default=200, help="greedy evaluation episodes")
    p.add_argument("--eval-max-steps", type=int, default=200, help="step limit in evaluation")
    p.add_argument("--seed", type=int, default=0, help="base seed of the fleet")
    p.add_argument("--seeds", type=int, default=1, help="fedsim paper: repeat for this many seeds")
    p.add_argument(
        "--learner",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [learner] (DQNConfig) field for every agent (repeatable)",
    )
    p.add_argument(
        "--task",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [task] (NavigationConfig) field for every agent (repeatable)",
    )
    p.add_argument(
        "--bridge",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [bridge] option for every agent (repeatable)",
    )
    p.add_argument(
        "--paper-reward",
        action="store_true",
        help="the paper's exact reward (+1 goal) and gamma 0.9 instead of fedsim's tuned "
        "goal_reward=10, gamma=0.95",
    )
    p.add_argument("--no-report", action="store_true", help="skip the report")
    return p


def _run_parser() -> argparse.ArgumentParser:
    p = build_parser()
    p.add_argument("--agents", type=int, default=3, help="number of robots")
    p.add_argument(
        "--strategy", default="fedavg", help="server strategy (fedserver --list-strategies)"
    )
    p.add_argument("-S", "--strategy-param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--local", action="store_true", help="train each agent alone (no server)")
    p.add_argument(
        "--layouts", default="default", help="comma-separated layouts, cycled over agents"
    )
    p.add_argument("--eval-layout", help="also evaluate every final model on this layout")
    p.add_argument("--delays", default="0", help="comma-separated per-episode delays in seconds")
    p.add_argument(
        "--speeds",
        default="1",
        help="comma-separated factors on each robot's forward and turn speeds (cycled)",
    )
    p.add_argument("--malicious", type=int, default=0, help="how many agents are Byzantine")
    p.add_argument("--attack", default="sign_flip", help="sign_flip, scale, noise, nan, random")
    p.add_argument(
        "--group",
        default="",
        help="report label shared by runs that differ only by --seed (fedsim report pools "
        "them and gives success over seeds)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    mode = argv.pop(0) if argv and argv[0] in ("paper", "report", "run") else "run"
    try:
        if mode == "report":
            from fedclient.report import write_report

            if len(argv) != 1:
                raise ValueError("usage: fedsim report RESULTS_DIR")
            write_report(Path(argv[0]))
            print(Path(argv[0]) / "report.md")
            return 0
        if mode == "paper":
            args = build_parser().parse_args(argv)
            batches = paper_specs(args)
        else:
            args = _run_parser().parse_args(argv)
            spec = FleetSpec(
                name=".",
                group=args.group,
                agents=args.agents,
                strategy=args.strategy,
                strategy_params=dict(kv.split("=", 1) for kv in args.strategy_param),
                federated=not args.local,
                layouts=tuple(args.layouts.split(",")),
                eval_layout=args.eval_layout,
                delays=_floats(args.delays, "--delays"),
                speeds=_floats(args.speeds, "--speeds"),
                malicious=args.malicious,
                attack=args.attack,
                **_common(args),
            )
            batches = [[spec]]
    except ValueError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 2
    try:
        wall = run_specs(batches, args.out)
    except KeyboardInterrupt:
        print("fedsim: interrupted; every process it started was stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 1
    (args.out / "wall_time.json").write_text(json.dumps({"seconds": wall}))
    print(f"fedsim: finished in {wall:.1f} s", file=sys.stderr)
    if not args.no_report:
        from fedclient.report import write_report

        try:
            write_report(args.out)
        except ValueError as exc:
            print(f"fedsim: error: {exc}", file=sys.stderr)
            return 1
        print(args.out / "report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
