"""The environment a robot trains on: the navigation task on its bridge, or any Gymnasium id."""

from __future__ import annotations

from pathlib import Path

from fedclient.config import RobotConfig
from fedclient.learner.base import Env


def make_env(cfg: RobotConfig) -> Env:
    """The navigation task on the configured bridge, with the episode limit (``TimeLimit``:
    ``[train] max_episode_steps``, else the task's 200). ``close()`` closes a bridge it built,
    which stops a real base."""
    from fedclient.task import MAX_EPISODE_STEPS, NavigationEnv, TimeLimit

    if cfg.bridge_type == "sim":
        try:
            env = NavigationEnv(config=cfg.task, bridge_options=dict(cfg.bridge_options))
        except ValueError as exc:  # (the task's own checks name their [task] keys)
            if cfg.source is None or not str(exc).startswith("bridge "):
                raise
            raise _from_file(cfg.source, exc) from exc
    else:
        from bridges import make_bridge

        try:
            bridge = make_bridge(cfg.bridge_type, **cfg.bridge_options)
        except ValueError as exc:
            if cfg.source is None:
                raise
            raise _from_file(cfg.source, exc) from exc
        env = NavigationEnv(bridge, config=cfg.task, owns_bridge=True)
    return TimeLimit(env, cfg.train.max_episode_steps or MAX_EPISODE_STEPS)


def _from_file(source: Path, exc: ValueError) -> ValueError:
    """A bridge's option error, naming the robot file and its ``[bridge]`` section: the
    bridge checks its options only when it is built (its module may need rclpy, pybullet)."""
    return ValueError(f"{source}: [bridge]: {exc}")


def make_gym_env(env_id: str, max_episode_steps: int | None = None) -> Env:
    """A registered Gymnasium environment, limited to ``max_episode_steps`` steps per episode
    (None: its registered limit); an unknown id is a ``ValueError``."""
    import gymnasium

    try:
        return gymnasium.make(env_id, max_episode_steps=max_episode_steps)
    except gymnasium.error.Error as exc:
        raise ValueError(f"--env {env_id!r}: {exc}") from exc
