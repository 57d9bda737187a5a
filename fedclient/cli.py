"""``fedclient``: the robot's command line.

    fedclient train --config ROBOT.toml [--episodes N | --steps N] [--out DIR] [--eval-episodes M]
    fedclient train --env CartPole-v1 --steps 20000 --out DIR      (any Gymnasium env id)
    fedclient run   --config ROBOT.toml                            (the federated loop)
    fedclient eval  --config ROBOT.toml --model FILE --episodes N --out DIR
    fedclient init-model --config ROBOT.toml --out init.npz       (for fedserver --initial-model)

``train`` and ``eval`` print the evaluation's mean return as the last line of stdout (a bare
number, for scripts); everything else goes to stderr.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

from fedclient.config import RobotConfig, load_robot_config, parse_robot_config


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedclient", description="Federated Double-DQN robot client.")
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


def _positive(name: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise ValueError(f"--{name} must be a positive integer, got {value}")


def _gym_env(env_id: str, args: argparse.Namespace) -> tuple[RobotConfig, Any]:
    import gymnasium

    import fedclient  # noqa: F401  (registers fedrl/Navigation-v0)

    data: dict[str, Any] = {"robot": {"id": env_id.replace("/", "_")}}
    if args.learner_config is not None:
        learner = load_robot_config(args.learner_config).learner.to_dict()
        data["learner"] = learner
    cfg = parse_robot_config(data)
    try:
        env = gymnasium.make(env_id)
    except gymnasium.error.Error as exc:
        raise ValueError(f"--env {env_id!r}: {exc}") from exc
    return cfg, env


def _cmd_train(args: argparse.Namespace) -> float:
    from fedclient.runner import make_env, train_local

    _positive("episodes", args.episodes)
    _positive("steps", args.steps)
    _positive("eval-episodes", args.eval_episodes)
    if args.env is not None:
        cfg, env = _gym_env(args.env, args)
        out = args.out or Path("runs") / cfg.robot.id
    else:
        cfg = load_robot_config(args.config)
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
    _report(summary, out)
    return summary["mean_return"]


def _cmd_run(args: argparse.Namespace) -> float:
    from dataclasses import replace

    from fedclient.runner import run_federated

    _positive("eval-episodes", args.eval_episodes)
    cfg = load_robot_config(args.config)
    if args.server:
        cfg = replace(cfg, server=replace(cfg.server, address=args.server))
    out = args.out or cfg.out_dir
    summary = run_federated(cfg, out, args.eval_episodes or cfg.train.eval_episodes)
    _report(summary, out)
    return summary["mean_return"]


def _cmd_eval(args: argparse.Namespace) -> float:
    from fedclient.learner import DQNAgent
    from fedclient.runner import load_model, make_env, run_evaluation

    _positive("episodes", args.episodes)
    cfg = load_robot_config(args.config)
    weights = load_model(args.model)
    env = make_env(cfg)
    try:
        agent = DQNAgent.for_env(env, cfg.learner)
        agent.set_weights(weights)
        summary = run_evaluation(
            cfg, agent, args.out, args.episodes or cfg.train.eval_episodes, env=env
        )
    finally:
        env.close()
    _report(summary, args.out)
    return summary["mean_return"]


def _cmd_init_model(args: argparse.Namespace) -> float:
    """The operator's initial global model: the network the robots' learner starts from
    (seeded by [learner].seed), so the server never takes it from a robot."""
    from fedclient.learner import DQNAgent
    from fedclient.runner import make_env, save_model

    cfg = load_robot_config(args.config)
    env = make_env(cfg)
    try:
        weights = DQNAgent.for_env(env, cfg.learner).get_weights()
    finally:
        env.close()
    save_model(args.out, weights)
    print(f"fedclient: initial model ({len(weights)} tensors) -> {args.out}", file=sys.stderr)
    return 0.0


def _report(summary: dict[str, float], out: Path) -> None:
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _on_sigterm)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
        from bridges import BridgeError
        from fedclient.client import FederationClientError

        commands = {
            "train": _cmd_train,
            "run": _cmd_run,
            "eval": _cmd_eval,
            "init-model": _cmd_init_model,
        }
        try:
            mean = commands[args.command](args)
        except (ValueError, BridgeError) as exc:
            print(f"fedclient: error: {exc}", file=sys.stderr)
            return 2
        except FederationClientError as exc:  # e.g. a refused credential: say so, no traceback
            print(f"fedclient: error: the federation server: {exc}", file=sys.stderr)
            return 1
    except KeyboardInterrupt as exc:
        what = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(
            f"fedclient: {what}; the robot was stopped, the checkpoint allows resuming",
            file=sys.stderr,
        )
        return 143 if isinstance(exc, _Terminated) else 130
    if args.command != "init-model":
        print(f"{mean:.6f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
