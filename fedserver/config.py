"""Server configuration: one frozen dataclass, built from a TOML file and/or command-line flags.

TOML layout (every key optional; flags given on the command line win)::

    [server]
    listen = "127.0.0.1:50051"
    min_clients = 2
    rounds = 4
    round_deadline = 600.0      # seconds
    state_dir = "state"
    initial_model = "init.npz"  # optional; otherwise the first client uploads it
    max_upload_mb = 1024
    clip_norm = 10.0            # optional L2 bound on every update's delta
    sync_updates = true         # fsync each update before acknowledging it (see below)
    metrics_port = 9100         # optional Prometheus endpoint (127.0.0.1)
    log_format = "text"         # or "json"

    [strategy]
    name = "fedavg"
    weighted = true             # every other key is a parameter of the strategy
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from fedrl.options import check_field_types, require, require_choice
from fedrl.tomlfile import read_toml
from fedserver.strategies import make_strategy

_MB = 1 << 20


@dataclass(frozen=True, kw_only=True)
class ServerConfig:
    """Everything the server needs to run; validated on construction."""

    listen: str = "127.0.0.1:50051"
    """``HOST:PORT`` to bind; port 0 picks a free port (the bound port is logged)."""
    strategy: str = "fedavg"
    """Strategy name (``fedserver --list-strategies`` shows them all)."""
    strategy_params: Mapping[str, Any] = field(default_factory=dict)
    """Strategy parameters, as TOML values or ``key=value`` strings from the command line."""
    min_clients: int = 1
    """Updates a synchronous round needs before it may close at its deadline."""
    rounds: int = 4
    """Global versions to produce (synchronous rounds, or async aggregations); then complete."""
    round_deadline: float = 600.0
    """Seconds a synchronous round waits for all registered clients before closing with at
    least ``min_clients`` updates (it keeps waiting, past the deadline, until it has them)."""
    state_dir: Path = Path("state")
    """Directory of the durable state (SQLite + model files); created if missing."""
    initial_model: Path | None = None
    """An ``.npz`` of named float arrays to start from; without it the first client's initial
    model becomes version 0."""
    max_upload_bytes: int = 1024 * _MB
    """Largest update payload accepted."""
    chunk_bytes: int = _MB
    """Size of the data chunks the server streams (clients are told to use the same)."""
    clip_norm: float | None = None
    """If set, every update's delta is scaled down to at most this global L2 norm."""
    max_wait: float = 30.0
    """Longest a download long-poll is held before answering NotModified."""
    sync_updates: bool = True
    """fsync every accepted update's file before acknowledging it, so it survives a power cut.
    ``false`` hands the file to the kernel before the acknowledgement instead: that survives
    the server being killed at any moment (SIGKILL), but a power cut or kernel crash may lose
    acknowledged updates not yet folded into a version (a restart then drops them with an
    ``update_lost`` warning). Global versions are always fsynced. On this project's VM disk
    (~400 MB/s) the fsync is most of a 40 MB upload's time (BENCHMARKS.md)."""
    keep_versions: int = 8
    """Model files kept on disk (older ones are pruned; their metadata stays)."""
    metrics_port: int | None = None
    """Serve Prometheus metrics on 127.0.0.1:PORT when set."""
    log_format: str = "text"
    """``text`` (key=value) or ``json`` log lines."""

    def __post_init__(self) -> None:
        check_field_types(self)
        host, sep, port = self.listen.rpartition(":")
        valid = bool(sep and host) and port.isdigit() and int(port) <= 65535
        require(valid, "listen", "must be HOST:PORT", self.listen)
        for name in ("min_clients", "rounds", "max_upload_bytes", "chunk_bytes", "keep_versions"):
            value = getattr(self, name)
            require(value >= 1, name, "must be a positive integer", value)
        for name in ("round_deadline", "max_wait"):
            value = getattr(self, name)
            require(value > 0, name, "must be a positive number of seconds", value)
        if self.clip_norm is not None:
            require(self.clip_norm > 0, "clip_norm", "must be positive", self.clip_norm)
        if self.metrics_port is not None:
            port_ok = 0 <= self.metrics_port <= 65535
            require(port_ok, "metrics_port", "must be 0..65535", self.metrics_port)
        require_choice("log_format", self.log_format, ("text", "json"))


_SERVER_KEYS = {f.name for f in fields(ServerConfig)} - {"strategy", "strategy_params"}
_TOML_ALIASES = {"max_upload_mb": "max_upload_bytes"}


def load_toml(path: Path) -> dict[str, Any]:
    """Read a server TOML file into ``ServerConfig`` keyword arguments (errors name the key)."""
    data = read_toml(path)
    unknown_sections = set(data) - {"server", "strategy"}
    if unknown_sections:
        raise ValueError(
            f"{path}: unknown section(s) {sorted(unknown_sections)}; "
            "expected [server] and [strategy]"
        )
    for name in ("server", "strategy"):
        if not isinstance(data.get(name, {}), Mapping):
            raise ValueError(f"{path}: [{name}] must be a table")
    kwargs: dict[str, Any] = {}
    for key, value in data.get("server", {}).items():
        target = _TOML_ALIASES.get(key, key)
        if target not in _SERVER_KEYS:
            raise ValueError(
                f"{path}: unknown key [server].{key}; valid keys: "
                f"{sorted((_SERVER_KEYS - set(_TOML_ALIASES.values())) | set(_TOML_ALIASES))}"
            )
        if key == "max_upload_mb":
            value = int(value * _MB) if isinstance(value, int | float) else value
        if target in ("state_dir", "initial_model") and isinstance(value, str):
            value = (
                (path.parent / value).resolve() if not Path(value).is_absolute() else Path(value)
            )
        kwargs[target] = value
    strategy = dict(data.get("strategy", {}))
    if "name" in strategy:
        if not isinstance(strategy["name"], str):
            raise ValueError(f"{path}: [strategy].name must be a string, got {strategy['name']!r}")
        kwargs["strategy"] = strategy.pop("name")
    kwargs["strategy_params"] = strategy
    return kwargs


def build_config(path: Path | None, overrides: Mapping[str, Any]) -> ServerConfig:
    """TOML values (if a file is given) overridden by explicit flag values (not None).

    Every error is a ``ValueError``; one about a value from the file names the file and its
    section (``server.toml: [server]: rounds must be ...``). The strategy and its parameters
    are checked here too (by building the strategy once), so a bad one fails before serving.
    """
    from_file: dict[str, Any] = load_toml(path) if path is not None else {}
    file_params = dict(from_file.pop("strategy_params", {}))
    try:
        config = ServerConfig(**from_file, strategy_params=file_params)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: [server]: {exc}") from exc
    flags = {k: v for k, v in overrides.items() if k != "strategy_params" and v is not None}
    flag_params = dict(overrides.get("strategy_params") or {})
    try:
        config = replace(config, **flags, strategy_params={**file_params, **flag_params})
    except TypeError as exc:
        raise ValueError(str(exc)) from exc
    try:
        make_strategy(config.strategy, config.strategy_params)
    except ValueError as exc:
        from_toml = "strategy" in from_file and "strategy" not in flags
        if path is not None and (from_toml or set(file_params) - set(flag_params)):
            raise ValueError(f"{path}: [strategy]: {exc}") from exc
        raise
    return config
