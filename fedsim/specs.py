"""What fedsim runs: a fleet configuration (:class:`FleetSpec`) and each robot's files.

A robot gets a plain robot TOML (``configs/<id>.toml``, what a production robot's file would
hold) and, for the experiment, command-line options of fedsim's robot entry point
(:func:`robot_args`: its attack, its straggler delay), never keys in the TOML.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fedserver.sampling import SampleSpec, check_sample, cohort_size
from fedsim.hooks import ATTACKS

TUNED_TASK: dict[str, Any] = {"goal_reward": 10.0}
"""fedsim's task settings unless ``--paper-reward``. The paper's +1 goal is worth no more than
hovering near the target for +0.1 a step (0.1 / (1 - gamma) >= 1 for gamma >= 0.9), so greedy
policies learn to hover; a +10 goal makes reaching it the better plan (measured: 93% greedy
success for one agent in 800 episodes, against 60-67% with the paper's reward)."""
PAPER_TASK: dict[str, Any] = {"goal_reward": 1.0}
"""fedsim's task settings with ``--paper-reward``: the paper's +1 goal, no longer the task's
default (which is now fedsim's tuned +10)."""
TUNED_LEARNER: dict[str, Any] = {"gamma": 0.95}
"""fedsim's learner settings unless ``--paper-reward`` (which uses the paper's gamma 0.9)."""
PAPER_LEARNER: dict[str, Any] = {"gamma": 0.9}
BRIDGE_TYPES = ("sim", "ros2")
STANDIN_OPTIONS = ("latency", "accel", "angular_accel", "odom_noise", "odom_drift", "robot",
                   "cmd_timeout", "pose_rate", "pose_noise", "operator")  # fmt: skip
"""The stand-in robots' options fedsim passes on (``python -m bridges.ros2.sim_base --KEY``)."""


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
    bridge_type: str = "sim"
    """``sim``: each robot runs the PyBullet bridge in its own process. ``ros2``: each robot
    is a ROS 2 robot, the PyBullet arena behind ROS 2 topics (``bridges.ros2.sim_base``), and
    drives it through the ``ros2`` bridge on its simulated clock: a deployment's dress
    rehearsal on one machine."""
    standin: dict[str, Any] = field(default_factory=dict)
    """With ``ros2``: options of the stand-in robots (``latency``, ``accel``,
    ``angular_accel``, ``odom_noise``, ``odom_drift``, ``robot``, ``cmd_timeout``, and
    ``pose_rate`` / ``pose_noise``: a localisation fix the robots then use, ``operator``:
    seconds after which a stand-in operator carries a stuck base free, 2 by default, 0 for
    none; ``STANDIN_OPTIONS``)."""
    sample: SampleSpec | None = None
    """Client sampling (``fedserver --sample``): each round trains this many of the agents
    (an integer) or this fraction of them, drawn with the fleet's seed; None: every agent."""
    tensorboard: str | None = None
    """A TensorBoard log directory: every robot's and the server's runs go below it
    (:func:`tensorboard_dir`), so one ``tensorboard --logdir`` shows the whole fleet."""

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
        if self.bridge_type not in BRIDGE_TYPES:
            raise ValueError(
                f"--bridge type must be one of {', '.join(BRIDGE_TYPES)}, got {self.bridge_type!r}"
            )
        unknown = sorted(set(self.standin) - set(STANDIN_OPTIONS))
        if unknown:
            raise ValueError(
                f"--standin: unknown option(s) {', '.join(unknown)}; known: "
                f"{', '.join(STANDIN_OPTIONS)}"
            )
        if self.standin and self.bridge_type != "ros2":
            raise ValueError("--standin needs --bridge ros2 (it sets up the ROS 2 stand-ins)")
        if self.sample is not None:
            check_sample(self.sample)
            if not self.federated:
                raise ValueError("--sample needs a federated run (not --local)")
            if isinstance(self.sample, int) and self.sample > self.agents:
                raise ValueError(
                    f"--sample ({self.sample}) must not exceed --agents ({self.agents})"
                )
        from fedclient.task import NavigationConfig
        from fedrl.options import build_options

        build_options(NavigationConfig, self.task, owner="--task")  # (before anything starts)
        if self.attack not in ATTACKS[1:]:
            raise ValueError(
                f"--attack must be one of {', '.join(ATTACKS[1:])}, got {self.attack!r}"
            )

    @property
    def round_size(self) -> int:
        """Robots whose updates close a round: every agent, or the sampled cohort."""
        return self.agents if self.sample is None else cohort_size(self.sample, self.agents)

    @property
    def rounds(self) -> int:
        return self.episodes // self.round_every

    def agent_ids(self) -> list[str]:
        return [f"agent-{i + 1}" for i in range(self.agents)]

    def agent_seed(self, index: int) -> int:
        """The seed of agent ``index`` (0-based): environment, layout and learner."""
        return self.seed * 1000 + index + 1


def host_port(host: str, port: int) -> str:
    """``HOST:PORT`` (an IPv6 host in brackets)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def toml_section(name: str, values: dict[str, Any]) -> str:
    """A TOML ``[name]`` section holding ``values`` (TOML-friendly scalars and lists)."""
    return f"[{name}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in values.items())


def robot_toml(
    spec: FleetSpec,
    index: int,
    out: Path,
    port: int,
    layout: str | None = None,
    namespace: str | None = None,
    host: str = "127.0.0.1",
    credentials: Mapping[str, str] | None = None,
    tensorboard: str | None = None,
) -> str:
    """The robot file of agent ``index`` (0-based) of ``spec``: nothing but robot settings.

    ``out`` is the run directory as the file names it (absolute, or relative to the file's
    directory), the server is at ``host:port``; ``credentials`` are the robot's ``[server]``
    credential keys (``token_file``, ``tls_ca``: paths as the file names them), for a
    federated run. With a ``ros2`` fleet, ``namespace`` is where the agent's stand-in robot
    serves. ``tensorboard``: the robot's TensorBoard directory, as the file names it (fedsim
    chooses it: ``fedsim.launch.robot_tensorboard``)."""
    aid = spec.agent_ids()[index]
    seed = spec.agent_seed(index)
    robot = {"id": aid, "seed": seed, "out": str(out / "agents" / aid)}
    if tensorboard is not None:
        robot["tensorboard"] = tensorboard
    train: dict[str, Any] = {
        "episodes": spec.episodes,
        "episodes_per_round": spec.round_every,
        "eval_episodes": spec.eval_episodes,
    }
    if spec.max_episode_steps is not None:
        train["max_episode_steps"] = spec.max_episode_steps
    world = layout or spec.layouts[index % len(spec.layouts)]
    task = dict(spec.task)
    speed = spec.speeds[index % len(spec.speeds)]
    if speed != 1.0:
        from fedclient.task import NavigationConfig

        default = NavigationConfig()
        for key in ("forward_speed", "turn_speed"):
            task[key] = float(task.get(key, getattr(default, key))) * speed
    if spec.bridge_type == "ros2":
        bridge = {**ros2_bridge(spec, world, seed, namespace or ""), **spec.bridge}
    else:
        bridge = {"type": "sim", "layout": world, "layout_seed": seed, "randomisation_seed": seed}
        bridge.update(spec.bridge)
    return "\n".join(
        [
            toml_section("robot", robot),
            toml_section("server", {"address": host_port(host, port), **(credentials or {})}),
            toml_section("train", train),
            toml_section("learner", {"seed": seed, **spec.learner}),
            toml_section("task", task),
            toml_section("bridge", bridge),
        ]
    )


def tensorboard_dir(spec: FleetSpec, who: str) -> str | None:
    """Where ``who`` (an agent id, or ``server``) of ``spec`` writes its TensorBoard scalars:
    ``<tensorboard>/<configuration>/<who>`` (None without ``--tensorboard``)."""
    if spec.tensorboard is None:
        return None
    return str((Path(spec.tensorboard) / spec.name / who).resolve())


def _world(spec: FleetSpec) -> dict[str, Any]:
    """The task's control period, arena and rays, which the stand-in's world must match."""
    from fedclient.task import NavigationConfig

    cfg = NavigationConfig.from_mapping(spec.task)
    return {
        "period": cfg.control_period,
        "arena_size": cfg.arena_size,
        "rays": cfg.range_rays,
        "ray_length": cfg.range_max,
    }


def ros2_bridge(spec: FleetSpec, layout: str, seed: int, namespace: str) -> dict[str, Any]:
    """The ``[bridge]`` of a ``ros2`` fleet's robot: its stand-in at ``namespace``, driven on
    the stand-in's clock with stamped commands (exact lockstep)."""
    from bridges.sim.bridge import ROBOTS

    world = _world(spec)
    bridge: dict[str, Any] = {
        "type": "ros2",
        "namespace": namespace,
        "period": world["period"],
        "use_sim_time": True,
        "clock_topic": f"{namespace}/clock",
        "cmd_vel_type": "twist_stamped",
        "contact_topic": "contact",
        "status_topic": "status",
        "layout": layout,
        "layout_seed": seed,
        "arena_size": world["arena_size"],
        "robot_radius": ROBOTS[str(spec.standin.get("robot", "diffbot"))].footprint_radius,
    }
    if world["rays"]:
        bridge.update(scan_topic="scan", rays=world["rays"], ray_length=world["ray_length"])
    if spec.standin.get("pose_rate"):  # the stand-in plays a localisation system too
        bridge["pose_topic"] = "amcl_pose"
    return bridge


def standin_args(spec: FleetSpec, layout: str, seed: int, namespace: str) -> list[str]:
    """``python -m bridges.ros2.sim_base`` options of a ``ros2`` fleet's robot at ``namespace``."""
    world = _world(spec)
    args = [
        "bridges.ros2.sim_base", "--world", "pybullet", "--namespace", namespace,
        "--layout", layout, "--layout-seed", str(seed), "--arena-size", repr(world["arena_size"]),
        "--rays", str(world["rays"]), "--scan-range", repr(world["ray_length"]),
        "--clock", "--clock-topic", f"{namespace}/clock", "--strict",
        "--cmd-vel-type", "twist_stamped",
        # a site operator who carries a stuck base free 2 s after its driver asks: nobody
        # else would come, and the robot would wait operator_wait (600 s) (--standin
        # operator=0 takes them away)
        "--operator", "2",
    ]  # fmt: skip
    for key, value in spec.standin.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    return args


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
