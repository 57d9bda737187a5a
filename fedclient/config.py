"""One TOML file per robot: who it is, which server, how it learns, the task and the bridge.

Sim-to-real is a change of the ``[bridge]`` section only::

    [robot]
    id = "robot-1"              # client id at the server (letters, digits, _.:@-)
    seed = 1                    # seeds the environment (the learner has its own seed)
    out = "runs/robot-1"        # model, logs, checkpoint (relative to this file)

    [server]
    address = "127.0.0.1:50051"
    token_file = "robot-1.token"  # from `fedserver robots add robot-1`, or mTLS:
    tls_ca = "certs/ca.pem"       # the fleet's CA (TLS); with tls_cert / tls_key: mTLS

    [train]
    episodes = 800              # local training (``fedclient train``)
    episodes_per_round = 200    # E: local episodes between two pushes (``fedclient run``)
    eval_episodes = 200

    [learner]                   # fedclient.learner.DQNConfig fields
    [task]                      # fedclient.task.NavigationConfig fields
    [bridge]
    type = "sim"                # "sim", or any installed bridge; the other keys are its options
    layout = "default"

Errors name the file, the section and the key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

from fedclient.credentials import ClientCredentials
from fedclient.learner import DQNConfig
from fedclient.task import NavigationConfig
from fedrl.netaddr import is_loopback, split_host_port
from fedrl.tomlfile import read_toml

ATTACKS = ("none", "sign_flip", "scale", "noise", "nan", "random")


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    id: str = "robot-0"
    """Client id at the federation server."""
    seed: int = 0
    """Seed of the environment (spawns, layouts)."""
    out: str = "runs/robot"
    """Output directory: model, logs, checkpoint (relative paths: to the config file)."""
    episode_delay: float = 0.0
    """Artificial wall-clock delay per training episode in seconds (simulated stragglers)."""
    attack: str = "none"
    """Make this robot Byzantine for robustness experiments: "sign_flip", "scale", "noise",
    "nan" or "random" (an update from a freshly initialised network); "none" is honest."""
    attack_scale: float = 10.0
    """Magnitude of the "scale" and "noise" attacks."""

    def __post_init__(self) -> None:
        if not self.id or len(self.id) > 128:
            raise ValueError(f"id must be 1-128 characters, got {self.id!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.episode_delay < 0:
            raise ValueError(f"episode_delay must be >= 0, got {self.episode_delay}")
        if self.attack not in ATTACKS:
            raise ValueError(f"attack must be one of {', '.join(ATTACKS)}, got {self.attack!r}")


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
    """Seconds one call may take before it is retried."""
    retry_max_elapsed: float = 300.0
    """Seconds of failed retries (server down) before the robot gives up."""
    status_poll: float = 2.0
    """Seconds between status queries while training, so a robot stops a round that nobody
    will aggregate once the run completes (one small RPC each)."""

    def __post_init__(self) -> None:
        split = split_host_port(self.address)
        if split is None:
            raise ValueError(f"address must be HOST:PORT, got {self.address!r}")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_cert and tls_key go together: give both or neither")
        if self.tls_cert and not self.tls_ca:
            raise ValueError("tls_cert (mTLS) needs tls_ca, the CA of the server's certificate")
        if not self.tls_ca and not self.insecure and not is_loopback(split[0]):
            raise ValueError(
                f"refusing a plaintext connection to {self.address}: set tls_ca (the fleet's "
                "CA), or insecure = true to accept that anyone on the network can read it"
            )
        if self.call_timeout <= 0 or self.retry_max_elapsed < 0:
            raise ValueError("call_timeout must be > 0 and retry_max_elapsed >= 0")
        if self.status_poll <= 0:
            raise ValueError("status_poll must be > 0")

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
    eval_max_steps: int = 200
    """Step limit of an evaluation episode (the paper's 200)."""
    progress_every: int = 50
    """When not on a terminal, log a progress line every this many episodes."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{f.name} must be a positive integer, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """A whole robot file, validated."""

    robot: RobotSection = field(default_factory=RobotSection)
    server: ServerSection = field(default_factory=ServerSection)
    train: TrainSection = field(default_factory=TrainSection)
    learner: DQNConfig = field(default_factory=DQNConfig)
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
        out = Path(self.robot.out)
        if out.is_absolute() or self.source is None:
            return out
        return self.source.parent / out


_SECTIONS: dict[str, type] = {
    "robot": RobotSection,
    "server": ServerSection,
    "train": TrainSection,
}


def _build(cls: type, values: Mapping[str, Any], where: str) -> Any:
    """Instantiate a section dataclass, turning unknown keys and wrong types into errors."""
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(names)}")
    for key, value in values.items():
        expected = hints[key]
        ok = {
            int: isinstance(value, int) and not isinstance(value, bool),
            float: isinstance(value, int | float) and not isinstance(value, bool),
            str: isinstance(value, str),
            bool: isinstance(value, bool),
        }.get(expected, True)
        if not ok:
            raise ValueError(
                f"{where}.{key}: expected {expected.__name__}, got {type(value).__name__} {value!r}"
            )
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from exc


def parse_robot_config(data: Mapping[str, Any], source: Path | None = None) -> RobotConfig:
    """Validate a parsed TOML document (see the module docstring)."""
    prefix = f"{source}: " if source is not None else ""
    allowed = {*_SECTIONS, "learner", "task", "bridge"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"{prefix}unknown section(s) {unknown}; valid: {sorted(allowed)}")
    for name in allowed:
        if name in data and not isinstance(data[name], Mapping):
            raise ValueError(f"{prefix}[{name}] must be a table")
    sections = {
        name: _build(cls, data.get(name, {}), f"{prefix}[{name}]")
        for name, cls in _SECTIONS.items()
    }
    try:
        learner = DQNConfig.from_mapping(data.get("learner", {}))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{prefix}[learner]: {exc}") from exc
    try:
        task = NavigationConfig.from_mapping(data.get("task", {}))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{prefix}[task]: {exc}") from exc
    bridge = dict(data.get("bridge", {}))
    bridge_type = bridge.pop("type", "sim")
    if not isinstance(bridge_type, str):
        raise ValueError(f"{prefix}[bridge].type must be a string, got {bridge_type!r}")
    return RobotConfig(
        robot=sections["robot"],
        server=sections["server"],
        train=sections["train"],
        learner=learner,
        task=task,
        bridge_type=bridge_type,
        bridge_options=bridge,
        source=source,
    )


def load_robot_config(path: Path) -> RobotConfig:
    """Read and validate a robot TOML file."""
    data = read_toml(path)
    return parse_robot_config(data, source=path)
