"""What fedsim runs: a fleet configuration (:class:`FleetSpec`) and each robot's files.

A robot gets a plain robot TOML (``configs/<id>.toml``, what a production robot's file would
hold) and, for the experiment, command-line options of fedsim's robot entry point
(:func:`robot_args`: its attack, its straggler delay), never keys in the TOML.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedsim.hooks import ATTACKS

TUNED_TASK: dict[str, Any] = {"goal_reward": 10.0}
"""fedsim's task settings unless ``--paper-reward``. The paper's +1 goal is worth no more than
hovering near the target for +0.1 a step (0.1 / (1 - gamma) >= 1 for gamma >= 0.9), so greedy
policies learn to hover; a +10 goal makes reaching it the better plan (measured: 93% greedy
success for one agent in 800 episodes, against 60-67% with the paper's reward)."""
TUNED_LEARNER: dict[str, Any] = {"gamma": 0.95}
"""fedsim's learner settings unless ``--paper-reward`` (which uses the paper's gamma 0.9)."""
PAPER_LEARNER: dict[str, Any] = {"gamma": 0.9}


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
    max_episode_steps: int | None = None
    """The robots' episode limit, in training and evaluation (None: the task's 200)."""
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
    attack_scale: float = 10.0
    """Magnitude of the ``scale`` and ``noise`` attacks."""
    learner: dict[str, Any] = field(default_factory=dict)
    task: dict[str, Any] = field(default_factory=dict)
    bridge: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("agents", "episodes", "round_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"--max-episode-steps must be >= 1, got {self.max_episode_steps}")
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
        if self.attack not in ATTACKS[1:]:
            raise ValueError(
                f"--attack must be one of {', '.join(ATTACKS[1:])}, got {self.attack!r}"
            )

    @property
    def rounds(self) -> int:
        return self.episodes // self.round_every

    def agent_ids(self) -> list[str]:
        return [f"agent-{i + 1}" for i in range(self.agents)]

    def agent_seed(self, index: int) -> int:
        """The seed of agent ``index`` (0-based): environment, layout and learner."""
        return self.seed * 1000 + index + 1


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
    """The robot file of agent ``index`` (0-based) of ``spec``: nothing but robot settings
    (``token_file``: its credential, for a federated run)."""
    aid = spec.agent_ids()[index]
    seed = spec.agent_seed(index)
    robot = {"id": aid, "seed": seed, "out": str(out / "agents" / aid)}
    train: dict[str, Any] = {
        "episodes": spec.episodes,
        "episodes_per_round": spec.round_every,
        "eval_episodes": spec.eval_episodes,
    }
    if spec.max_episode_steps is not None:
        train["max_episode_steps"] = spec.max_episode_steps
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


def robot_args(spec: FleetSpec, index: int) -> list[str]:
    """The experiment options of agent ``index`` for ``python -m fedsim.robot``: the last
    ``malicious`` agents attack; each waits its (cycled) ``delays`` entry per episode."""
    args = []
    if index >= spec.agents - spec.malicious:
        args += ["--attack", spec.attack, "--attack-scale", repr(spec.attack_scale)]
    delay = spec.delays[index % len(spec.delays)]
    if delay:
        args += ["--episode-delay", repr(delay)]
    return args


def paper_specs(common: dict[str, Any], first_seed: int, seeds: int) -> list[list[FleetSpec]]:
    """The paper's protocol: a local 1-agent base case, then 2 and 3 agents with FedAvg,
    repeated for ``seeds`` seeds from ``first_seed`` (``common``: the other FleetSpec fields).

    The base case and the 2-agent fleet run side by side (3 processes), then the 3-agent
    fleet: on 2 cores that keeps both busy without oversubscribing them much."""
    batches: list[list[FleetSpec]] = []
    for seed in range(first_seed, first_seed + seeds):
        prefix = f"seed-{seed}/" if seeds > 1 else ""
        groups = [
            ("1-agent-local", 1, False),
            ("2-agents-fedavg", 2, True),
            ("3-agents-fedavg", 3, True),
        ]
        specs = [
            FleetSpec(name=prefix + g, group=g, agents=n, federated=fed, **{**common, "seed": seed})
            for g, n, fed in groups
        ]
        batches += [specs[:2], specs[2:]]
    return batches
