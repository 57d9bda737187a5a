"""``fedclient``: the robot's command line.

    fedclient train  --config ROBOT.toml [--episodes N | --steps N] [--out DIR] [--eval-episodes M]
    fedclient train  --env Pendulum-v1 [--learner ppo] [--steps N] --out DIR  (any Gymnasium id)
    fedclient run    --config ROBOT.toml                           (the federated loop)
    fedclient eval   --config ROBOT.toml --model FILE --episodes N --out DIR
    fedclient export --model DIR/model.npz --format onnx|torchscript [--out FILE]
    fedclient drive  --config ROBOT.toml --policy policy.onnx [--episodes N]   (no torch)
                     [--allow-task-change]   (a policy trained for another [task]: logged)
    fedclient init-model --config ROBOT.toml --out init.npz    (for fedserver --initial-model)

``train`` and ``run`` take ``--tensorboard DIR`` (or ``[robot] tensorboard``): per-episode
TensorBoard scalars. ``train --env`` starts from the id's preset (``fedclient/presets.toml``:
a budget and a ``[learner]``), else PPO's defaults for 100,000 steps.

Any command with a ``ros2`` bridge takes standard ROS arguments after ``--ros-args`` (remaps
``-r cmd_vel:=/base/cmd_vel``, ``-r __ns:=/robot2``, parameters ``-p max_linear:=0.8``,
``--params-file``), as any ROS 2 node does; they reach the bridge's node.

``train``, ``run``, ``eval`` and ``drive`` print the mean return as the last line of stdout (a
bare number, for scripts), ``export`` the file it wrote; everything else goes to stderr.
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
from typing import TYPE_CHECKING

from fedclient.config import RobotConfig, load_robot_config, parse_robot_config
from fedclient.learner.base import Env
from fedrl.memory import tune_malloc

if TYPE_CHECKING:
    from fedclient.presets import Preset


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedclient", description="Federated learning robot client.")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train locally, without a server")
    src = t.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=Path, help="robot TOML (navigation task on its bridge)")
    src.add_argument("--env", help="a registered Gymnasium environment id instead of the task")
    t.add_argument("--learner-config", type=Path, help="with --env: TOML whose [learner] is used")
    t.add_argument("--learner", help="with --env: this learner with its defaults (ddqn, ppo...)")
    t.add_argument("--seed", type=int, help="with --env: seed of the environment and the learner")
    budget = t.add_mutually_exclusive_group()
    budget.add_argument("--episodes", type=int, help="training episodes ([train].episodes)")
    budget.add_argument("--steps", type=int, help="training environment steps")
    t.add_argument("--out", type=Path, help="output directory ([robot].out)")
    t.add_argument("--eval-episodes", type=int, help="greedy evaluation episodes")
    t.add_argument("--tensorboard", type=Path, help="TensorBoard directory ([robot].tensorboard)")

    r = sub.add_parser("run", help="the federated loop: join, train E episodes, push, repeat")
    r.add_argument("--config", type=Path, required=True, help="robot TOML")
    r.add_argument("--server", help="HOST:PORT, overriding [server].address")
    r.add_argument("--out", type=Path, help="output directory ([robot].out)")
    r.add_argument("--eval-episodes", type=int, help="greedy evaluation episodes at the end")
    r.add_argument("--tensorboard", type=Path, help="TensorBoard directory ([robot].tensorboard)")

    e = sub.add_parser("eval", help="evaluate a saved or global model greedily")
    e.add_argument("--config", type=Path, required=True, help="robot TOML")
    e.add_argument("--model", type=Path, required=True, help="a model.npz")
    e.add_argument("--episodes", type=int, help="evaluation episodes ([train].eval_episodes)")
    e.add_argument("--out", type=Path, required=True, help="where eval.jsonl is written")

    x = sub.add_parser("export", help="a model as an ONNX or TorchScript policy file")
    x.add_argument("--model", type=Path, required=True, help="a model.npz (model.json beside it)")
    x.add_argument("--format", choices=("onnx", "torchscript"), default="onnx")
    x.add_argument("--out", type=Path, help="the policy file (default: beside the model)")
    x.add_argument("--config", type=Path, help="robot TOML, for a model without its model.json")

    d = sub.add_parser("drive", help="run an exported ONNX policy on the robot (no torch)")
    d.add_argument("--config", type=Path, required=True, help="robot TOML (its bridge and task)")
    d.add_argument("--policy", type=Path, required=True, help="a policy.onnx (fedclient export)")
    d.add_argument("--episodes", type=int, help="episodes to drive ([train].eval_episodes)")
    d.add_argument("--out", type=Path, help="where drive.jsonl is written ([robot].out)")
    d.add_argument(
        "--allow-task-change",
        action="store_true",
        help="drive a policy trained for other [task] speeds, period or observation (logged)",
    )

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


def _load_config(args: argparse.Namespace, *, learner: bool = True) -> RobotConfig:
    """The robot file, with the command line's ROS arguments given to a ros2 bridge and its
    ``--tensorboard`` directory."""
    cfg = load_robot_config(args.config, learner=learner)
    cfg = _with_tensorboard(cfg, getattr(args, "tensorboard", None))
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


def _with_tensorboard(cfg: RobotConfig, directory: Path | None) -> RobotConfig:
    if directory is None:
        return cfg
    return replace(cfg, robot=replace(cfg.robot, tensorboard=str(directory.resolve())))


def _gym_env(env_id: str, args: argparse.Namespace) -> tuple[RobotConfig, Env, Preset]:
    """A robot config for a Gymnasium id (its learner from --learner-config, --learner or the
    id's preset) and the env, with its registered episode limit."""
    from fedclient.envs import make_gym_env
    from fedclient.presets import preset_for

    preset = preset_for(env_id)
    if args.learner is not None and args.learner_config is not None:
        raise ValueError("give --learner or --learner-config, not both")
    learner = {"type": args.learner} if args.learner is not None else dict(preset.learner)
    robot: dict[str, object] = {"id": env_id.replace("/", "_")}
    if args.seed is not None:
        robot["seed"] = learner["seed"] = args.seed
    from fedclient.task import NAVIGATION_ID

    # (the hovering check judges a learner against the navigation task's rewards only)
    navigation = env_id == NAVIGATION_ID
    cfg = parse_robot_config({"robot": robot, "learner": learner}, navigation=navigation)
    if args.learner_config is not None:
        given = load_robot_config(args.learner_config, navigation=navigation)
        cfg = replace(
            cfg, learner_type=given.learner_type, learner=given.learner, train=given.train
        )
    cfg = _with_tensorboard(cfg, args.tensorboard)
    return cfg, make_gym_env(env_id, cfg.train.max_episode_steps), preset


def _cmd_train(args: argparse.Namespace) -> float:
    from fedclient.envs import make_env
    from fedclient.local import train_local

    _positive("episodes", args.episodes)
    _positive("steps", args.steps)
    _positive("eval-episodes", args.eval_episodes)
    steps = args.steps
    if args.env is None and args.seed is not None:
        raise ValueError(
            "--seed goes with --env (a robot file has [robot] seed and [learner] seed)"
        )
    if args.env is not None:
        if args.ros_args:
            raise ValueError("--ros-args needs --config with a ros2 bridge, not --env")
        cfg, env, preset = _gym_env(args.env, args)
        out = args.out or Path("runs") / cfg.robot.id
        episodes = args.episodes
        if not (args.episodes or args.steps):
            episodes, steps = preset.episodes, preset.steps
    else:
        cfg = _load_config(args)
        env = make_env(cfg)
        out = args.out or cfg.out_dir
        episodes = args.episodes if args.episodes or args.steps else cfg.train.episodes
    eval_episodes = args.eval_episodes or cfg.train.eval_episodes
    try:
        summary = train_local(
            cfg, out, env=env, episodes=episodes, steps=steps, eval_episodes=eval_episodes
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
    """Evaluate a model file greedily on the robot, after the check a global model from the
    server must pass (finite tensors that fit the learner, finite outputs on probes): a model
    with NaN Q-values would otherwise drive "forward" on every step."""
    from fedclient.envs import make_env
    from fedclient.evaluation import run_evaluation
    from fedclient.learner import make_learner
    from fedclient.model_check import ModelCheck
    from fedclient.model_io import load_model

    _positive("episodes", args.episodes)
    cfg = _load_config(args)
    weights = load_model(args.model)
    env = make_env(cfg)
    try:
        space = (env.observation_space, env.action_space)
        learner = make_learner(cfg.learner_type, cfg.learner, *space)
        problem = ModelCheck(cfg, env, learner, seed=cfg.robot.seed).problem(weights)
        if problem is not None:
            raise ValueError(f"{args.model}: {problem}; not evaluated")
        learner.set_weights(weights)
        summary = run_evaluation(
            cfg, learner, args.out, args.episodes or cfg.train.eval_episodes, env=env
        )
    finally:
        env.close()
    report(summary, args.out)
    return summary["mean_return"]


def _cmd_export(args: argparse.Namespace) -> str:
    from fedclient.export import card_from_config, export

    card = None
    if args.config is not None:
        card = card_from_config(load_robot_config(args.config))
    path = export(args.model, args.format, args.out, env_card=card)
    print(f"export: {args.format} policy -> {path}", file=sys.stderr)
    return str(path)


def _cmd_drive(args: argparse.Namespace) -> float:
    from fedclient.drive import drive

    _positive("episodes", args.episodes)
    cfg = _load_config(args, learner=False)
    out = args.out or cfg.out_dir
    episodes = args.episodes or cfg.train.eval_episodes
    summary = drive(cfg, args.policy, episodes, out, allow_task_change=args.allow_task_change)
    report(summary, out, what="drive")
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


def report(summary: dict[str, float], out: Path, *, what: str = "eval") -> None:
    """The one-line evaluation summary on stderr (what every robot command ends with)."""
    print(
        f"{what}: {summary['episodes']:.0f} episodes, mean return {summary['mean_return']:.4f}, "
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
    command: Callable[[], float | str | None],
    *,
    prog: str = "fedclient",
    verbose: bool = False,
    uses_torch: bool = True,
) -> int:
    """Run one robot command as the ``fedclient`` command line does; returns the exit status.

    SIGTERM is handled like Ctrl-C (so every ``finally`` runs and a real base is stopped), logs
    go to stderr, torch uses one thread, and the command's result (the evaluation's mean return)
    is the last line of stdout (a command returning None prints nothing). Bad configuration or
    input exits 2, a federation server that refuses or cannot be reached 1, an interruption 130
    (143 for SIGTERM). ``fedsim``'s robot entry point runs its commands through this too.
    ``uses_torch=False`` (``drive``) leaves torch unimported.
    """
    signal.signal(signal.SIGTERM, _on_sigterm)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        if uses_torch:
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
        print(mean if isinstance(mean, str) else f"{mean:.6f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    tune_malloc()  # (fedrl.memory: freed messages reused, not faulted in again)
    own, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(own)
    args.ros_args = ros_args
    commands: dict[str, Callable[[argparse.Namespace], float | str | None]] = {
        "train": _cmd_train,
        "run": _cmd_run,
        "eval": _cmd_eval,
        "export": _cmd_export,
        "drive": _cmd_drive,
        "init-model": _cmd_init_model,
    }
    return run_command(
        lambda: commands[args.command](args),
        verbose=args.verbose,
        uses_torch=args.command != "drive",
    )


if __name__ == "__main__":
    sys.exit(main())
