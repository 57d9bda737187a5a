"""``fedclient``: the robot's command line.

    fedclient train --config ROBOT.toml [--episodes N | --steps N] [--out DIR] [--eval-episodes M]
    fedclient train --env CartPole-v1 --steps 20000 --out DIR      (any Gymnasium env id)
    fedclient run   --config ROBOT.toml                            (the federated loop)
    fedclient eval  --config ROBOT.toml --model FILE --episodes N --out DIR
    fedclient init-model --config ROBOT.toml --out init.npz       (for fedserver --initial-model)

Any command with a ``ros2`` bridge takes standard ROS arguments after ``--ros-args`` (remaps
``-r cmd_vel:=/base/cmd_vel``, ``-r __ns:=/robot2``, parameters ``-p max_linear:=0.8``,
``--params-file``), as any ROS 2 node does; they reach the bridge's node.

``train`` and ``eval`` print the evaluation's mean return as the last line of stdout (a bare
number, for scripts); everything else goes to stderr.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from fedclient.config import RobotConfig, load_robot_config, parse_robot_config
from fedclient.learner.base import Env


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedclient", description="Federated learning robot client.")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train locally, without a server")
    src = t.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=Path, help="robot TOML (navigation task on its bridge)")
    src.add_argument("--env", help="a registered Gymnasium environment id instead of the task")
    t.add_argument("--learner-config", type=Path, help="with --env: TOML whose [learner] is used")
    budget = t.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, help="training episodes ([train].episodes)")
    budget.add_argument("--steps", type=int, help="training environment steps")
    t.add_argument("--out", type=Path, help="output directory ([robot].out)")
    t.add_argument("--eval-episodes", type=int, help="greedy evaluation episodes")

    r = sub.add_parser("run", help="the federated loop: join, train E episodes, push, repeat")
    r.add_argument("--config", type=Path, required=True, help="robot TOML")
    r.add_argument("--server", help="HOST:PORT, overriding [server].address")
    r.add_argument("--out", type=Path, help="output directory ([robot].out)")
    r.add_argument("--eval-episodes", type=int, help="greedy evaluation episodes at the end")

    e = sub.add_parser("eval", help="evaluate a saved or global model greedily")
    e.add_argument("--config", type=Path, required=True, help="robot TOML")
    e.add_argument("--model", type=Path, required=True, help="a model.npz")
    e.add_argument("--episodes", type=int, help="evaluation episodes ([train].eval_episodes)")
    e.add_argument("--out", type=Path, required=True, help="where eval.jsonl is written")

    i = sub.add_parser(
        "init-model", help="write the learner's initial network (for fedserver --initial-model)"
    )
    i.add_argument("--config", type=Path, required=True, help="robot TOML ([learner], [task])")
    i.add_argument("--out", type=Path, required=True, help="the .npz to write")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """``argv`` without its ``--ros-args ... [--]`` blocks, and the ROS arguments they held."""
    own: list[str] = []
    ros: list[str] = []
    inside = False
    for token in argv:
        if token == "--ros-args":
            inside = True
        elif inside and token == "--":
            inside = False
        else:
            (ros if inside else own).append(token)
    return own, ros


def _load_config(args: argparse.Namespace) -> RobotConfig:
    """The robot file, with the command line's ROS arguments given to a ros2 bridge."""
    cfg = load_robot_config(args.config)
    if not args.ros_args:
        return cfg
    if cfg.bridge_type != "ros2":
        raise ValueError(
            f"--ros-args only applies to a ros2 bridge; {args.config} has type = "
            f"{cfg.bridge_type!r}"
        )
    options = {
        **cfg.bridge_options,
        "ros_args": (*cfg.bridge_options.get("ros_args", ()), *args.ros_args),
    }
    return replace(cfg, bridge_options=options)


def _positive(name: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise ValueError(f"--{name} must be a positive integer, got {value}")


def _gym_env(env_id: str, args: argparse.Namespace) -> tuple[RobotConfig, Env]:
    """A robot config for a Gymnasium id (its learner from --learner-config) and the env, with
    its registered episode limit."""
    from fedclient.envs import make_gym_env

    cfg = parse_robot_config({"robot": {"id": env_id.replace("/", "_")}})
    if args.learner_config is not None:
        given = load_robot_config(args.learner_config)
        cfg = replace(
            cfg, learner_type=given.learner_type, learner=given.learner, train=given.train
        )
    return cfg, make_gym_env(env_id, cfg.train.max_episode_steps)


def _cmd_train(args: argparse.Namespace) -> float:
    from fedclient.envs import make_env
    from fedclient.local import train_local

    _positive("episodes", args.episodes)
    _positive("steps", args.steps)
    _positive("eval-episodes", args.eval_episodes)
    if args.env is not None:
        if args.ros_args:
            raise ValueError("--ros-args needs --config with a ros2 bridge, not --env")
        cfg, env = _gym_env(args.env, args)
        out = args.out or Path("runs") / cfg.robot.id
    else:
        cfg = _load_config(args)
        env = make_env(cfg)
        out = args.out or cfg.out_dir
    episodes = args.episodes if args.episodes or args.steps else cfg.train.episodes
    eval_episodes = args.eval_episodes or cfg.train.eval_episodes
    try:
        summary = train_local(
            cfg, out, env=env, episodes=episodes, steps=args.steps, eval_episodes=eval_episodes
        )
    finally:
        env.close()
    report(summary, out)
    return summary["mean_return"]


def _cmd_run(args: argparse.Namespace) -> float:
    from fedclient.federated import run_federated

    _positive("eval-episodes", args.eval_episodes)
    cfg = _load_config(args)
    if args.server:
        cfg = replace(cfg, server=replace(cfg.server, address=args.server))
    out = args.out or cfg.out_dir
    summary = run_federated(cfg, out, args.eval_episodes or cfg.train.eval_episodes)
    report(summary, out)
    return summary["mean_return"]


def _cmd_eval(args: argparse.Namespace) -> float:
    from fedclient.envs import make_env
    from fedclient.evaluation import run_evaluation
    from fedclient.learner import make_learner
    from fedclient.model_io import load_model

    _positive("episodes", args.episodes)
    cfg = _load_config(args)
    weights = load_model(args.model)
    env = make_env(cfg)
    try:
        space = (env.observation_space, env.action_space)
        learner = make_learner(cfg.learner_type, cfg.learner, *space)
        learner.set_weights(weights)
        summary = run_evaluation(
            cfg, learner, args.out, args.episodes or cfg.train.eval_episodes, env=env
        )
    finally:
        env.close()
    report(summary, args.out)
    return summary["mean_return"]


def _cmd_init_model(args: argparse.Namespace) -> None:
    """The operator's initial global model: the network the robots' learner starts from
    (seeded by its [learner] options), so the server never takes it from a robot."""
    from fedclient.envs import make_env
    from fedclient.learner import make_learner
    from fedclient.model_io import save_model

    cfg = _load_config(args)
    env = make_env(cfg)
    try:
        learner = make_learner(
            cfg.learner_type, cfg.learner, env.observation_space, env.action_space
        )
        weights = learner.get_weights()
    finally:
        env.close()
    save_model(args.out, weights)
    print(f"fedclient: initial model ({len(weights)} tensors) -> {args.out}", file=sys.stderr)


def report(summary: dict[str, float], out: Path) -> None:
    """The one-line evaluation summary on stderr (what every robot command ends with)."""
    print(
        f"eval: {summary['episodes']:.0f} episodes, mean return {summary['mean_return']:.4f}, "
        f"success {summary['success_rate']:.1%}, collision {summary['collision_rate']:.1%}, "
        f"timeout {summary['timeout_rate']:.1%}, mean steps {summary['mean_steps']:.1f} "
        f"-> {out}",
        file=sys.stderr,
    )


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that every ``finally`` runs: the bridge is closed, which
    stops a real base instead of leaving it on its last command."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated


def run_command(
    command: Callable[[], float | None], *, prog: str = "fedclient", verbose: bool = False
) -> int:
    """Run one robot command as the ``fedclient`` command line does; returns the exit status.

    SIGTERM is handled like Ctrl-C (so every ``finally`` runs and a real base is stopped), logs
    go to stderr, torch uses one thread, and the command's result (the evaluation's mean return)
    is the last line of stdout (a command returning None prints nothing). Bad configuration or
    input exits 2, a federation server that refuses or cannot be reached 1, an interruption 130
    (143 for SIGTERM). ``fedsim``'s robot
    entry point runs its commands through this too.
    """
    signal.signal(signal.SIGTERM, _on_sigterm)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
        from bridges import BridgeError
        from fedclient.client import FederationClientError

        try:
            mean = command()
        except (ValueError, BridgeError) as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        except FederationClientError as exc:  # the server refused, or could not be reached
            print(f"{prog}: error: the federation server: {exc}", file=sys.stderr)
            return 1
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(
            f"{prog}: {what}; the robot was stopped, the checkpoint allows resuming",
            file=sys.stderr,
        )
        return 143 if isinstance(exc, _Terminated) else 130
    if mean is not None:
        print(f"{mean:.6f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    own, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)
    args.ros_args = ros_args
    commands: dict[str, Callable[[argparse.Namespace], float | None]] = {
        "train": _cmd_train,
        "run": _cmd_run,
        "eval": _cmd_eval,
        "init-model": _cmd_init_model,
    }
    return run_command(lambda: commands[args.command](args), verbose=args.verbose)


if __name__ == "__main__":
    sys.exit(main())
