"""One TOML file per robot: who it is, which server, how it learns, the task and the bridge.

Sim-to-real is a change of the ``[bridge]`` section only::

    [robot]
    id = "robot-1"              # client id at the server (letters, digits, _.:@-)
    seed = 1                    # seeds the environment (the learner has its own seed)
    out = "runs/robot-1"        # model, logs, checkpoint (relative to this file)
    tensorboard = "runs/tb/robot-1"   # optional: TensorBoard scalars (needs fedrl[tensorboard])

    [server]
    address = "127.0.0.1:50051"
    token_file = "robot-1.token"  # from `fedserver robots add robot-1`, or mTLS:
    tls_ca = "certs/ca.pem"       # the fleet's CA (TLS); with tls_cert / tls_key: mTLS
    capabilities_file = "/run/robot-1/state.toml"  # optional: docked = true, battery = 0.15

    [train]
    episodes = 800              # local training (``fedclient train``)
    episodes_per_round = 200    # E: local episodes between two pushes (``fedclient run``)
    eval_episodes = 200
    max_episode_steps = 200     # the episode limit, training and evaluation alike

    [learner]
    type = "ddqn"               # the default; any installed learner (``fedrl.learners``)
    gamma = 0.95                # the other keys are its options (ddqn: DQNConfig fields)
    [task]                      # fedclient.task.NavigationConfig fields
    [bridge]
    type = "sim"                # "sim", or any installed bridge; the other keys are its options
    layout = "default"

Errors name the file, the section and the key. A robot file holds only what a robot needs:
experiment knobs (Byzantine attacks, straggler delays) belong to ``fedsim``, which adds them
through its own robot entry point, and are refused here with a message saying so.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fedclient.credentials import ClientCredentials
from fedclient.learner.registry import DEFAULT_LEARNER, learner_config
from fedclient.task import NavigationConfig
from fedrl.codec import DEFAULT_MIN_TRANSFER_RATE
from fedrl.ids import ID_RULE, is_valid_id
from fedrl.netaddr import is_loopback, split_host_port
from fedrl.options import build_options, check_field_types, require, require_positive
from fedrl.tomlfile import read_toml

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    id: str = "robot-0"
    """Client id at the federation server (the server's rule: ``fedrl.ids``)."""
    seed: int = 0
    """Seed of the environment (spawns, layouts); each federated round's from it and the round
    (:meth:`round_seed`)."""
    out: str = "runs/robot"
    """Output directory: model, logs, checkpoint (relative paths: to the config file)."""
    tensorboard: str | None = None
    """A directory for this robot's TensorBoard scalars (relative paths: to the config file;
    ``--tensorboard DIR`` overrides it). None: no TensorBoard."""

    def __post_init__(self) -> None:
        check_field_types(self)
        require(is_valid_id(self.id), "id", f"must be {ID_RULE}", self.id)
        require(self.seed >= 0, "seed", "must be >= 0", self.seed)

    def round_seed(self, round_: int) -> int:
        """Seed of the first ``reset`` of federated round ``round_`` (1-based): ``seed`` itself
        in round 1 (as ``fedclient train`` seeds its run), then a seed drawn from ``(seed,
        round_)``. Every round is seeded, so its spawns and targets depend on these two only:
        a robot restarted from its checkpoint at any round sees what it saw the first time,
        where an unseeded reset would draw from OS entropy."""
        if round_ == 1:
            return self.seed
        return int(np.random.SeedSequence((self.seed, round_)).generate_state(1)[0])


@dataclass(frozen=True, kw_only=True)
class ServerSection:
    address: str = "127.0.0.1:50051"
    """``HOST:PORT`` of the federation server."""
    tls_ca: str = ""
    """PEM CA the server's certificate must be signed by (``certs/ca.pem``); empty: no TLS."""
    tls_cert: str = ""
    """This robot's certificate (``fedserver certs robot ID``): mTLS, its CN is the id."""
    tls_key: str = ""
    """The private key of ``tls_cert``."""
    tls_server_name: str = ""
    """Expect this name in the server's certificate instead of the address's host."""
    token_file: str = ""
    """File holding this robot's token (``fedserver robots add ID``)."""
    insecure: bool = False
    """Allow a plaintext connection to a non-loopback address (its token travels in clear)."""
    call_timeout: float = 60.0
    """Seconds one call may take before it is retried (besides its long-poll; a call that
    moves the model also its bytes at ``min_transfer_rate``)."""
    min_transfer_rate: float = DEFAULT_MIN_TRANSFER_RATE
    """Bytes per second a model upload or download is given at least: a transfer of ``n``
    bytes may take ``call_timeout + n / min_transfer_rate`` seconds (1 MB/s by default:
    lower it for a slower link)."""
    retry_max_elapsed: float = 300.0
    """Seconds of failed retries (server down) before the robot gives up."""
    status_poll: float = 2.0
    """Seconds between status queries while training, so a robot stops a round that nobody
    will aggregate once the run completes (one small RPC each); and, while it waits for the
    version after its acknowledged update, between checks that the server still holds that
    update (a server that lost it in a power cut gets it again)."""
    capabilities_file: str = ""
    """A TOML file of facts the robot reports to the server (``docked = true``,
    ``battery = 0.15``, ``available = false``), written by whatever knows them (a dock or
    battery monitor, an operator) and re-read before each round; a server that samples robots
    (``fedserver --sample``) picks only available ones. See ``fedclient.availability``.
    Relative paths: to the config file. Empty: none."""

    def __post_init__(self) -> None:
        check_field_types(self)
        split = split_host_port(self.address)
        require(split is not None, "address", "must be HOST:PORT", self.address)
        require_positive("call_timeout", self.call_timeout)
        require_positive("min_transfer_rate", self.min_transfer_rate)
        require(
            self.retry_max_elapsed >= 0, "retry_max_elapsed", "must be >= 0", self.retry_max_elapsed
        )
        require_positive("status_poll", self.status_poll)
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_cert and tls_key go together: give both or neither")
        if self.tls_cert and not self.tls_ca:
            raise ValueError("tls_cert (mTLS) needs tls_ca, the CA of the server's certificate")
        if (
            split is not None
            and not self.tls_ca
            and not self.insecure
            and not is_loopback(split[0])
        ):
            raise ValueError(
                f"refusing a plaintext connection to {self.address}: set tls_ca (the fleet's "
                "CA), or insecure = true to accept that anyone on the network can read it"
            )

    def credentials(self, base: Path | None = None) -> ClientCredentials:
        """Read the credential files (relative paths: to ``base``, the config's directory)."""

        def path(value: str) -> Path | None:
            if not value:
                return None
            p = Path(value)
            return p if p.is_absolute() or base is None else base / p

        return ClientCredentials.from_files(
            tls_ca=path(self.tls_ca),
            tls_cert=path(self.tls_cert),
            tls_key=path(self.tls_key),
            tls_server_name=self.tls_server_name or None,
            token_file=path(self.token_file),
        )


@dataclass(frozen=True, kw_only=True)
class TrainSection:
    episodes: int = 800
    """Episodes of local training (``fedclient train``); the paper's 800."""
    episodes_per_round: int = 200
    """Local episodes between two pushes in ``fedclient run`` (the paper's 200)."""
    eval_episodes: int = 200
    """Greedy evaluation episodes at the end (the paper's 200)."""
    max_episode_steps: int | None = None
    """The episode limit (a Gymnasium ``TimeLimit``), in training and evaluation alike. None:
    the environment's own (the navigation task's 200, the paper's; a Gymnasium id's registered
    limit)."""
    progress_every: int = 50
    """When not on a terminal, log a progress line every this many episodes."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for name in ("episodes", "episodes_per_round", "eval_episodes", "progress_every"):
            value = getattr(self, name)
            require(value >= 1, name, "must be a positive integer", value)
        if self.max_episode_steps is not None:
            limit = self.max_episode_steps
            require(limit >= 1, "max_episode_steps", "must be a positive integer", limit)


def _default_learner() -> Any:
    return learner_config(DEFAULT_LEARNER, {})


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """A whole robot file, validated."""

    robot: RobotSection = field(default_factory=RobotSection)
    server: ServerSection = field(default_factory=ServerSection)
    train: TrainSection = field(default_factory=TrainSection)
    learner_type: str = DEFAULT_LEARNER
    """The ``[learner] type``: a name of ``fedclient.learner.registered_learners()``."""
    learner: Any = field(default_factory=_default_learner)
    """That learner's options (its ``Config`` dataclass; for ``ddqn`` a ``DQNConfig``)."""
    task: NavigationConfig = field(default_factory=NavigationConfig)
    bridge_type: str = "sim"
    bridge_options: Mapping[str, Any] = field(default_factory=dict)
    source: Path | None = None
    """The file this came from (relative paths resolve against its directory)."""

    def credentials(self) -> ClientCredentials:
        """The robot's credentials (``[server]`` files, relative to this config file)."""
        return self.server.credentials(self.source.parent if self.source is not None else None)

    @property
    def out_dir(self) -> Path:
        return self._path(self.robot.out)

    @property
    def capabilities_path(self) -> Path | None:
        """``[server] capabilities_file`` (None when unset), relative to the file."""
        file = self.server.capabilities_file
        return self._path(file) if file else None

    @property
    def tensorboard_dir(self) -> Path | None:
        """``[robot] tensorboard`` (None when unset), relative to the file."""
        return None if self.robot.tensorboard is None else self._path(self.robot.tensorboard)

    def _path(self, value: str) -> Path:
        path = Path(value)
        if path.is_absolute() or self.source is None:
            return path
        return self.source.parent / path


def hovering_outweighs_goal(learner: Any, task: NavigationConfig) -> str | None:
    """Why this learner would rather hover near the target than reach it (None: it would not).

    With the paper's first-step reference a robot that got closer and better aligned than at
    its start earns ``progress_reward`` for every step it then spends turning back and forth,
    and a time limit is a truncation the learner bootstraps past: to a learner discounting by
    ``gamma`` that is worth ``progress_reward / (1 - gamma)``, against ``goal_reward`` once for
    reaching the target. When hovering is worth as much, greedy policies learn to hover
    (docs/RESULTS.md). A warning, not an error: the paper's own reward (+1, gamma 0.9) is such
    a pair, and reproducing it is a legitimate experiment. Learners without a float ``gamma``
    option are not judged.
    """
    gamma = getattr(learner, "gamma", None)
    shaping = task.progress_reward
    if not isinstance(gamma, float) or shaping <= 0 or task.progress_reference != "initial":
        return None
    hovering = math.inf if gamma >= 1.0 else shaping / (1.0 - gamma)
    if hovering < task.goal_reward and not math.isclose(hovering, task.goal_reward):
        return None  # (a tie in exact arithmetic, 0.1 / (1 - 0.99) = 10, is one)
    return (
        f"[learner] gamma = {gamma} and [task] progress_reward = {shaping} make hovering near "
        f"the target worth {hovering:.3g} (progress_reward / (1 - gamma)), at least the "
        f"goal_reward of {task.goal_reward}: policies learn not to reach the target. Lower "
        "gamma or raise goal_reward (the DDQN defaults: gamma 0.95, goal_reward 10)"
    )


_SECTIONS: dict[str, type] = {
    "robot": RobotSection,
    "server": ServerSection,
    "train": TrainSection,
}
_ALL_SECTIONS = (*_SECTIONS, "learner", "task", "bridge")

_FEDSIM_ONLY = "is not a robot setting: it belongs to fedsim experiments"
_NOT_HERE: dict[tuple[str, str], str] = {
    ("robot", "attack"): f"{_FEDSIM_ONLY} (fedsim --malicious K --attack KIND)",
    ("robot", "attack_scale"): f"{_FEDSIM_ONLY} (fedsim --attack-scale X)",
    ("robot", "episode_delay"): f"{_FEDSIM_ONLY} (fedsim --delays SECONDS,...)",
    ("train", "eval_max_steps"): "is gone: one episode limit, [train] max_episode_steps, "
    "applies to training and evaluation alike",
    ("task", "max_steps"): "moved: the episode limit is [train] max_episode_steps",
}
"""Keys of earlier versions and of fedsim's experiments, refused with a pointer."""


def _table(data: Mapping[str, Any], name: str, prefix: str) -> dict[str, Any]:
    section = data.get(name, {})
    if not isinstance(section, Mapping):
        raise ValueError(f"{prefix}[{name}] must be a table")
    for key in section:
        if (name, key) in _NOT_HERE:
            raise ValueError(f"{prefix}[{name}].{key} {_NOT_HERE[name, key]}")
    return dict(section)


def _typed(section: dict[str, Any], what: str, default: str, prefix: str) -> str:
    """Pop the ``type`` key of a ``[learner]`` / ``[bridge]`` section."""
    kind = section.pop("type", default)
    if not isinstance(kind, str):
        raise ValueError(f"{prefix}[{what}].type must be a string, got {kind!r}")
    return kind


def parse_robot_config(
    data: Mapping[str, Any],
    source: Path | None = None,
    *,
    learner: bool = True,
    navigation: bool = True,
) -> RobotConfig:
    """Validate a parsed TOML document (see the module docstring). ``learner=False`` leaves
    the ``[learner]`` options unvalidated (``RobotConfig.learner`` is then their raw mapping):
    ``fedclient drive`` runs an exported policy and imports no learner (nor torch).
    ``navigation=False``: the learner trains on another environment (``fedclient train
    --env``), so it is not judged against the navigation task's rewards."""
    prefix = f"{source}: " if source is not None else ""
    unknown = sorted(set(data) - set(_ALL_SECTIONS))
    if unknown:
        raise ValueError(f"{prefix}unknown section(s) {unknown}; valid: {sorted(_ALL_SECTIONS)}")
    tables = {name: _table(data, name, prefix) for name in _ALL_SECTIONS}
    sections: dict[str, Any] = {
        name: build_options(cls, tables[name], owner=f"{prefix}[{name}]")
        for name, cls in _SECTIONS.items()
    }
    learner_type = _typed(tables["learner"], "learner", DEFAULT_LEARNER, prefix)
    options: Any = tables["learner"]
    if learner:
        options = learner_config(learner_type, options, owner=f"{prefix}[learner]")
    task = build_options(NavigationConfig, tables["task"], owner=f"{prefix}[task]")
    bridge_type = _typed(tables["bridge"], "bridge", "sim", prefix)
    problem = hovering_outweighs_goal(options, task) if navigation else None
    if problem:  # (here, not in RobotConfig: a command-line override must not say it again)
        log.warning("%s%s", prefix, problem)
    return RobotConfig(
        robot=sections["robot"],
        server=sections["server"],
        train=sections["train"],
        learner_type=learner_type,
        learner=options,
        task=task,
        bridge_type=bridge_type,
        bridge_options=tables["bridge"],
        source=source,
    )


def load_robot_config(path: Path, *, learner: bool = True, navigation: bool = True) -> RobotConfig:
    """Read and validate a robot TOML file (``learner``, ``navigation``: see
    :func:`parse_robot_config`)."""
    data = read_toml(path)
    return parse_robot_config(data, source=path, learner=learner, navigation=navigation)
