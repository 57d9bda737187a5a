"""``fedsim``: a whole fleet on this machine — a fedserver and N fedclient processes on loopback.

    fedsim --agents 3 --episodes 800 --round-every 200 --eval-episodes 200 --out runs/demo
    fedsim paper --out runs/paper          # the paper's protocol: 1 local, 2 and 3 federated
    fedsim report runs/paper               # (re)write the report of a results directory

Each agent gets its own PyBullet world (``--layouts``), seed, speed (``--speeds``), optional
straggler delay (``--delays``) or Byzantine behaviour (``--malicious K --attack KIND``): the
last two through fedsim's own robot entry point (``python -m fedsim.robot``), never through
the robot's TOML. Every process fedsim starts is stopped when it ends, fails or is interrupted
(``fedsim.launch``), so nothing is left running.

The robots are processes of this machine, or, with ``--backend ray [--ray-address HOST:PORT]``,
Ray actors placed anywhere on a cluster (``fedsim.backends``); the results are the same.

A results directory holds ``fedsim.json`` (the arguments), ``configs/`` (the robot TOMLs),
``server/`` (state and log), ``agents/<id>/`` (the robot outputs and log), and, once the
report is written, ``summary.json``, ``report.md`` and ``figures/`` (``fedsim.report``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fedrl.options import parse_key_value, toml_value
from fedserver.sampling import SampleSpec, parse_sample
from fedsim.backends import BACKENDS, RayOptions, open_backend
from fedsim.hooks import ATTACKS
from fedsim.launch import run_specs
from fedsim.specs import (
    PAPER_LEARNER,
    PAPER_TASK,
    STANDIN_OPTIONS,
    TUNED_LEARNER,
    TUNED_TASK,
    FleetSpec,
    paper_specs,
)


def _assignments(items: Sequence[str], flag: str, *, typed: bool = True) -> dict[str, Any]:
    """``KEY=VALUE`` options as a mapping; with ``typed``, values read as TOML values."""
    pairs = [parse_key_value(item, flag) for item in items]
    return {key: toml_value(raw) if typed else raw for key, raw in pairs}


def _floats(text: str, flag: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} expects comma-separated numbers, got {text!r}") from None


def _common(args: argparse.Namespace) -> dict[str, Any]:
    if args.eval_max_steps is not None:
        raise ValueError(
            "--eval-max-steps is gone: the episode limit is one setting for training and "
            "evaluation alike, --max-episode-steps N"
        )
    task = dict(PAPER_TASK if args.paper_reward else TUNED_TASK)
    learner = dict(PAPER_LEARNER if args.paper_reward else TUNED_LEARNER)
    task.update(_assignments(args.task, "--task"))
    learner.update(_assignments(args.learner, "--learner"))
    return {
        "episodes": args.episodes,
        "round_every": args.round_every,
        "eval_episodes": args.eval_episodes,
        "max_episode_steps": args.max_episode_steps,
        "seed": args.seed,
        "learner": learner,
        "task": task,
        "bridge": _assignments([b for b in args.bridge if "=" in b], "--bridge"),
        "bridge_type": _bridge_type(args.bridge),
        "standin": _assignments(args.standin, "--standin"),
        "tensorboard": str(args.tensorboard.resolve()) if args.tensorboard else None,
    }


def _bridge_type(items: Sequence[str]) -> str:
    """The bridge named by a bare ``--bridge NAME`` (``sim`` unless one is given)."""
    names = [b for b in items if "=" not in b]
    if len(names) > 1:
        raise ValueError(f"--bridge names one bridge type, got {', '.join(names)}")
    return names[0] if names else "sim"


_MODES = """other modes:
  fedsim paper --out DIR [--seeds N] [options]
      the paper's protocol: a robot alone, then 2 and 3 federated (fedsim paper --help)
  fedsim report RESULTS_DIR
      (re)write the report of a results directory (fedsim report --help)"""


def build_parser(
    prog: str = "fedsim", description: str = __doc__.splitlines()[0], epilog: str | None = None
) -> argparse.ArgumentParser:
    """The options of a fleet (``fedsim paper``'s; the run mode adds its own)."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=description,
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="results directory")
    p.add_argument("--episodes", type=int, default=800, help="training episodes per agent")
    p.add_argument("--round-every", type=int, default=200, help="episodes per federation round")
    p.add_argument("--eval-episodes", type=int, default=200, help="greedy evaluation episodes")
    p.add_argument(
        "--max-episode-steps",
        type=int,
        help="episode limit in training and evaluation (default: the task's 200)",
    )
    p.add_argument("--eval-max-steps", type=int, help=argparse.SUPPRESS)  # gone: a clear error
    p.add_argument("--seed", type=int, default=0, help="base seed of the fleet")
    p.add_argument("--seeds", type=int, default=1, help="fedsim paper: repeat for this many seeds")
    p.add_argument(
        "--learner",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a [learner] option for every agent (repeatable; type=NAME picks the learner)",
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
        metavar="NAME|KEY=VALUE",
        help="sim (default) or ros2: each robot a ROS 2 robot (the PyBullet arena behind ROS 2 "
        "topics) driven through the ros2 bridge; KEY=VALUE: a [bridge] option for every agent "
        "(repeatable)",
    )
    p.add_argument(
        "--standin",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --bridge ros2: an option of the stand-in robots "
        f"({', '.join(STANDIN_OPTIONS)}; repeatable)",
    )
    p.add_argument(
        "--paper-reward",
        action="store_true",
        help="the paper's exact reward (+1 goal) and gamma 0.9 instead of fedsim's tuned "
        "goal_reward=10, gamma=0.95",
    )
    p.add_argument(
        "--tensorboard",
        type=Path,
        help="TensorBoard log directory: every robot's and the server's scalars below it "
        "(<configuration>/<agent>, <configuration>/server); needs fedrl[tensorboard]",
    )
    p.add_argument("--no-report", action="store_true", help="skip the report")
    where = p.add_argument_group("where the robots run")
    where.add_argument(
        "--backend",
        choices=BACKENDS,
        default="processes",
        help="processes of this machine (default), or Ray actors on a cluster (fedrl[ray])",
    )
    where.add_argument(
        "--ray-address",
        metavar="HOST:PORT",
        help="with --backend ray: the cluster's head (default: a local Ray instance, started "
        "and stopped by fedsim)",
    )
    where.add_argument(
        "--robot-cpus", type=float, help="with --backend ray: CPUs each robot reserves (1)"
    )
    where.add_argument(
        "--robot-restarts",
        type=int,
        help="with --backend ray: how often a robot whose actor died is started again (1)",
    )
    where.add_argument(
        "--server-host",
        metavar="HOST",
        help="with --backend ray: the address the robots reach the federation server at "
        "(default: this node's address in the Ray cluster)",
    )
    return p


_RAY_FLAGS = {
    "ray_address": "address",
    "robot_cpus": "robot_cpus",
    "robot_restarts": "restarts",
    "server_host": "server_host",
}


def _ray_options(args: argparse.Namespace) -> RayOptions | None:
    """The ``--backend ray`` options; refused with another backend."""
    given = {key: getattr(args, flag) for flag, key in _RAY_FLAGS.items()}
    given = {key: value for key, value in given.items() if value is not None}
    if args.backend != "ray":
        if given:
            flag = next(f for f, k in _RAY_FLAGS.items() if k in given).replace("_", "-")
            raise ValueError(f"--{flag} needs --backend ray")
        return None
    return RayOptions(**given)


def _sample(text: str) -> SampleSpec:
    try:
        return parse_sample(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _paper_parser() -> argparse.ArgumentParser:
    return build_parser(
        "fedsim paper",
        "The paper's protocol: a robot trained alone, then 2 and 3 robots federated with "
        "FedAvg,\nrepeated for --seeds seeds from --seed; each configuration in a directory of "
        "--out,\nand the report of them all.",
    )


def _report_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fedsim report",
        description="(Re)write the report of a fedsim results directory: summary.json, "
        "report.md and figures/.",
    )
    p.add_argument("results", metavar="RESULTS_DIR", type=Path, help="a fedsim --out directory")
    return p


def _run_parser() -> argparse.ArgumentParser:
    p = build_parser(epilog=_MODES)
    p.add_argument("--agents", type=int, default=3, help="number of robots")
    p.add_argument(
        "--strategy", default="fedavg", help="server strategy (fedserver --list-strategies)"
    )
    p.add_argument("-S", "--strategy-param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--sample",
        type=_sample,
        help="client sampling: each round trains K of the agents (an integer) or a fraction "
        "of them (e.g. 0.5), drawn with --seed (fedserver --sample)",
    )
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
    p.add_argument("--attack", default="sign_flip", help=", ".join(ATTACKS[1:]))
    p.add_argument(
        "--attack-scale", type=float, default=10.0, help="magnitude of the scale and noise attacks"
    )
    p.add_argument(
        "--group",
        default="",
        help="report label shared by runs that differ only by --seed (fedsim report pools "
        "them and gives success over seeds)",
    )
    return p


def _run_spec(args: argparse.Namespace) -> FleetSpec:
    return FleetSpec(
        name=".",
        group=args.group,
        agents=args.agents,
        strategy=args.strategy,
        strategy_params=_assignments(args.strategy_param, "-S", typed=False),
        federated=not args.local,
        layouts=tuple(args.layouts.split(",")),
        eval_layout=args.eval_layout,
        delays=_floats(args.delays, "--delays"),
        speeds=_floats(args.speeds, "--speeds"),
        malicious=args.malicious,
        attack=args.attack,
        attack_scale=args.attack_scale,
        sample=args.sample,
        **_common(args),
    )


def _report(root: Path) -> int:
    from fedsim.report import write_report

    try:
        write_report(root)
    except ValueError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 1
    print(root / "report.md")
    return 0


def _run(batches: list[list[FleetSpec]], args: argparse.Namespace, ray: RayOptions | None) -> float:
    """Run the batches on the chosen backend, closed whatever happens; the wall time."""
    robots = max(sum(spec.agents for spec in batch) for batch in batches)
    backend = open_backend(args.backend, ray, robots)
    try:
        return run_specs(batches, args.out, backend)
    finally:
        backend.close()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    mode = argv.pop(0) if argv and argv[0] in ("paper", "report", "run") else "run"
    try:
        if mode == "report":
            from fedsim.report import write_report

            results = _report_parser().parse_args(argv).results
            write_report(results)
            print(results / "report.md")
            return 0
        if mode == "paper":
            args = _paper_parser().parse_args(argv)
            batches = paper_specs(_common(args), args.seed, args.seeds)
        else:
            args = _run_parser().parse_args(argv)
            batches = [[_run_spec(args)]]
        ray = _ray_options(args)
    except ValueError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 2
    try:
        wall = _run(batches, args, ray)
    except ValueError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fedsim: interrupted; every robot and server it started was stopped", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        print(f"fedsim: error: {exc}", file=sys.stderr)
        return 1
    (args.out / "wall_time.json").write_text(json.dumps({"seconds": wall}))
    print(f"fedsim: finished in {wall:.1f} s", file=sys.stderr)
    return 0 if args.no_report else _report(args.out)


if __name__ == "__main__":
    sys.exit(main())
