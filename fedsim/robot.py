"""``python -m fedsim.robot``: a fedclient robot with fedsim's experiment hooks installed.

    python -m fedsim.robot run   --config ROBOT.toml [--attack KIND [--attack-scale X]]
                                 [--episode-delay SECONDS]
    python -m fedsim.robot train --config ROBOT.toml [--episode-delay SECONDS]

``run`` is ``fedclient run`` and ``train`` is ``fedclient train`` (the robot file's episode
counts), with the hooks of ``fedsim.hooks``: a Byzantine robot's update transform and a
straggler's delay. The robot file itself is a plain one; a production robot cannot be made
Byzantine or slow through its configuration.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fedclient.cli import report, run_command
from fedclient.config import RobotConfig, load_robot_config
from fedclient.envs import make_env
from fedclient.federated import run_federated
from fedclient.hooks import Hooks
from fedclient.learner import Weights, make_learner
from fedclient.local import train_local
from fedrl.memory import tune_malloc
from fedsim.fleet import PROGRESS_FILE, ProgressFile
from fedsim.hooks import ATTACKS, attack, straggler


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fedsim.robot", description=__doc__.splitlines()[0])
    p.add_argument("command", choices=["run", "train"], help="fedclient run or fedclient train")
    p.add_argument("--config", type=Path, required=True, help="robot TOML")
    p.add_argument("--attack", default="none", choices=ATTACKS, help="Byzantine behaviour (run)")
    p.add_argument("--attack-scale", type=float, default=10.0, help="of scale and noise attacks")
    p.add_argument("--episode-delay", type=float, default=0.0, help="straggler delay, seconds")
    return p


def hooks_for(cfg: RobotConfig, args: argparse.Namespace) -> Hooks:
    """The hooks the options ask for, for the robot ``cfg``."""
    if args.episode_delay < 0:
        raise ValueError(f"--episode-delay must be >= 0, got {args.episode_delay}")

    def fresh() -> Weights:
        """A freshly initialised network of the robot's learner (its seeded initial one)."""
        env = make_env(cfg)
        try:
            spaces = (env.observation_space, env.action_space)
            return make_learner(cfg.learner_type, cfg.learner, *spaces).get_weights()
        finally:
            env.close()

    transform = attack(
        args.attack,
        scale=args.attack_scale,
        rng=np.random.default_rng(cfg.robot.seed),
        fresh=fresh,
    )
    return Hooks(
        transform_update=transform,
        wrap_training_env=straggler(args.episode_delay),
        progress=ProgressFile(cfg.out_dir / PROGRESS_FILE),
    )


def _run(args: argparse.Namespace) -> float:
    cfg = load_robot_config(args.config)
    out = cfg.out_dir
    hooks = hooks_for(cfg, args)
    if args.command == "run":
        summary = run_federated(cfg, out, cfg.train.eval_episodes, hooks=hooks)
    else:
        if args.attack != "none":
            raise ValueError("--attack applies to the federated loop (run) only")
        env = make_env(cfg)
        try:
            summary = train_local(
                cfg,
                out,
                env=env,
                episodes=cfg.train.episodes,
                steps=None,
                eval_episodes=cfg.train.eval_episodes,
                hooks=hooks,
            )
        finally:
            env.close()
    report(summary, out)
    return summary["mean_return"]


def main(argv: list[str] | None = None) -> int:
    tune_malloc()  # (fedrl.memory: as the fedclient command does)
    args = build_parser().parse_args(argv)
    return run_command(lambda: _run(args), prog="fedsim.robot")


if __name__ == "__main__":
    sys.exit(main())
