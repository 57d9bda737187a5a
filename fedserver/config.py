"""Server configuration: one frozen dataclass, built from a TOML file and/or command-line flags.

TOML layout (every key optional; flags given on the command line win)::

    [server]
    listen = "127.0.0.1:50051"
    min_clients = 2
    rounds = 4
    round_deadline = 600.0      # seconds
    sample = 5                  # optional: each round trains 5 sampled robots (or 0.3: 30 %)
    sample_seed = 0             # the draw's seed; min_battery = 0.2 (see fedserver.sampling)
    state_dir = "state"
    initial_model = "init.npz"  # optional; otherwise an operator credential uploads it
    max_upload_mb = 1024
    clip_norm = 10.0            # optional absolute L2 bound on every update's delta
    norm_bound = 3.0            # adaptive bound: a multiple of the median update norm (0: off)
    max_num_samples = 1000000   # largest num_samples an update may claim
    sync_updates = false        # true: fsync each update before acknowledging it
    reset_strategy_state = false  # true: a changed server optimiser starts from zero
    metrics_port = 9100         # optional Prometheus endpoint (127.0.0.1)
    log_format = "text"         # or "json"
    tls_cert = "certs/server.pem"   # TLS (required off loopback unless insecure = true)
    tls_key = "certs/server.key"
    client_ca = "certs/ca.pem"      # mTLS: robots authenticate with certificates
    auth = "token"              # "mtls" (the default with client_ca), "token", or "none"
    insecure = false            # allow plaintext / no auth on a non-loopback address

    [limits]                    # fedserver.config.Limits; the defaults suit most fleets
    client_timeout = 300.0

    [strategy]
    name = "fedavg"
    weighted = true             # every other key is a parameter of the strategy

    [upstream]                  # optional: this server is a site of another (see UpstreamConfig)
    address = "global.example:50051"
    tls_ca = "certs/global-ca.pem"
    token_file = "site-a.token"  # or tls_cert / tls_key (mTLS)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from fedrl.codec import DEFAULT_MIN_TRANSFER_RATE, MAX_CHUNK_BYTES, MIN_CHUNK_BYTES
from fedrl.ids import ID_RULE, is_valid_id
from fedrl.netaddr import is_loopback, split_host_port
from fedrl.options import check_field_types, require, require_choice, require_positive
from fedrl.tomlfile import read_toml
from fedserver.sampling import check_sample
from fedserver.strategies import Strategy, make_strategy

_MB = 1 << 20
AUTH_MODES = ("mtls", "token", "none")
MIN_UPLOAD_WINDOW_MB = 1 / 16
"""Smallest fixed upload window (64 KiB, HTTP/2's default)."""
MAX_UPLOAD_WINDOW_MB = 1024.0
"""Largest fixed upload window (HTTP/2's limit is 2 GiB - 1 byte)."""


@dataclass(frozen=True, kw_only=True)
class Limits:
    """What one client (or many) may hold of the server. The defaults let 1,000 robots
    (each with at most a download long-poll, a status call and an upload in flight) run on one
    server while no client, authenticated or not, can exhaust its memory, disk, registry or
    threads; a robot that trips a limit is told ``RESOURCE_EXHAUSTED`` and retries later."""

    max_concurrent_rpcs: int = 4096
    """RPCs in flight on the whole server; gRPC refuses the next with RESOURCE_EXHAUSTED.
    Every robot waiting for the next version holds one: raise it for a fleet of more than
    ~3,000 robots on one server."""
    max_streams_per_connection: int = 100
    """HTTP/2 streams one connection may open at once (a robot uses at most 3; 100 is
    HTTP/2's recommended minimum and grpc-go's default since the Rapid Reset attacks)."""
    calls_per_identity: int = 8
    """RPCs one identity may have in flight at once (a robot uses at most 3)."""
    uploads_per_identity: int = 2
    """Uploads one identity may have in flight (one, plus a retry of a connection that has not
    been noticed dead yet)."""
    upload_memory_mb: float = 1024.0
    """Receive buffers of all uploads in flight together; an upload beyond it waits its turn
    (first come, first served), at most ``upload_queue_wait``. (gRPC's own receive buffers
    come on top: ``upload_window_mb`` bounds them.)"""
    upload_window_mb: float = 1.0
    """HTTP/2 receive window of each stream: what a robot may send ahead of what the server
    has read. gRPC's own receive buffers hold at most about this per upload in flight, a
    waiting one included. A window moves at most ``window / round-trip time`` per upload:
    1 MiB is ~100 MB/s to a robot 10 ms away, more than Wi-Fi carries.

    0: gRPC grows each connection's window from its bandwidth-delay estimate (its BDP probe),
    up to 16 MiB a stream and with nothing bounding the total: 1,000 robots uploading 4 MB
    at once then held ~4 GiB in gRPC's buffers (BENCHMARKS.md). Use 0 for a server whose
    uploads come over long fast links (the global server of sites across a WAN)."""
    upload_queue_wait: float = 10.0
    """Longest an upload waits for room in ``upload_memory_mb``; then it is refused
    (``RESOURCE_EXHAUSTED``) and the robot retries later."""
    download_memory_mb: float = 512.0
    """Send buffers of all downloads in flight together; a download beyond it waits its
    turn (one always goes through)."""
    pending_memory_mb: float = 2048.0
    """Accepted updates waiting for aggregation kept in memory; past it they stay on disk only
    (they always are on disk) and are read back when the round closes.

    The plain mean streams and needs about one model more. A batch rule (median, trimmed
    mean, Krum, Bulyan, geomed, centered clipping) closes its round in a few models more too:
    it maps the updates past the budget from their files (page cache, which the kernel takes
    back under pressure, not process memory) and computes each delta a column block at a time
    as the rule reads it (``fedserver.strategies.lazy``), where it used to read the updates
    back and build every delta (2 x n x model bytes: 8 GB for 1,000 robots x 4 MB). Measured:
    a ``median`` round of ten 4 MB updates allocated < 6 models at close, 22 before
    (``tests/federation/test_robust_close_memory.py``)."""
    stream_idle_timeout: float = 30.0
    """An upload that sends nothing for this long is cut (slow-loris), its file deleted."""
    upload_timeout: float = 900.0
    """Longest one upload may take in total (a 1 GiB model at 2 MB/s)."""
    download_timeout: float = 900.0
    """Longest one download may take, long-poll included."""
    keepalive_time: float = 60.0
    """Seconds between the server's pings on an idle connection."""
    keepalive_timeout: float = 20.0
    """A connection whose ping is unanswered this long is closed (half-open peers)."""
    min_ping_interval: float = 10.0
    """Clients may ping at most this often (robots and sites ping every 30 s during a call);
    more is abuse: after three pings sooner than this with nothing sent to the client in
    between, the server ends the connection (GOAWAY ``too_many_pings``). Over 30 s, a robot's
    call on which the server sends nothing for four pings is cut (a long-poll under a
    ``max_wait`` over 90 s)."""
    connection_idle: float = 300.0
    """A connection with no call for this long is closed (robots reconnect transparently)."""
    connection_age: float = 3600.0
    """Connections are recycled after this long (a new handshake, gRPC's A9)."""
    connection_age_grace: float = 900.0
    """Calls in flight on a recycled connection get this long to finish."""
    join_rate: float = 50.0
    """Joins per second the whole server accepts (sustained)..."""
    join_burst: int = 1000
    """...and at once (a whole fleet starting together)."""
    joins_per_identity: int = 5
    """Joins one identity may make at once..."""
    identity_join_interval: float = 10.0
    """...and then one per this many seconds."""
    client_timeout: float = 300.0
    """A robot not heard from for this long (a fedclient robot calls at least every 20 s) is
    deregistered, so rounds stop waiting for it; it rejoins automatically when it returns."""
    max_capabilities_bytes: int = 4096
    """Total size of the capabilities a robot reports at join (keys and values)."""
    max_metadata_bytes: int = 16384
    """Size of a call's metadata (headers), enforced by gRPC."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "upload_window_mb":
                continue
            if isinstance(value, int):
                require(value >= 1, f.name, "must be a positive integer", value)
            else:
                require_positive(f.name, value)
        window = self.upload_window_mb
        require(
            window == 0 or MIN_UPLOAD_WINDOW_MB <= window <= MAX_UPLOAD_WINDOW_MB,
            "upload_window_mb",
            f"must be 0 (grown by gRPC) or {MIN_UPLOAD_WINDOW_MB:g} to {MAX_UPLOAD_WINDOW_MB:g}",
            window,
        )
        require(
            self.keepalive_time >= self.min_ping_interval,
            "keepalive_time",
            f"must be >= min_ping_interval ({self.min_ping_interval:g})",
            self.keepalive_time,
        )


class FileOptionError(ValueError):
    """A file an option names cannot be used: ``key`` is its ``ServerConfig`` field (the
    command line shows the flag or the TOML key the user gave), ``reason`` what is wrong."""

    def __init__(self, key: str, path: Path, reason: str) -> None:
        super().__init__(f"{key} {path}: {reason}")
        self.key = key
        self.path = path
        self.reason = reason


@dataclass(frozen=True, kw_only=True)
class UpstreamConfig:
    """The server this one is a *site* of (``--upstream HOST:PORT``, or ``[upstream]``).

    A site server is a robot of its upstream server: it presents the credential given here
    (a token from the upstream's ``fedserver robots add SITE``, or a certificate from its
    ``fedserver certs robot SITE``), aggregates its own robots' round and sends the result
    upstream as one update weighted by the site's samples (``fedserver.upstream``)."""

    address: str
    """``HOST:PORT`` of the upstream server."""
    tls_ca: Path | None = None
    """PEM CA the upstream server's certificate must be signed by; None: plaintext."""
    tls_cert: Path | None = None
    """This site's certificate at the upstream (mTLS; its CN is the site's id), with
    ``tls_key``."""
    tls_key: Path | None = None
    """The private key of ``tls_cert``."""
    tls_server_name: str = ""
    """Expect this name in the upstream's certificate instead of the address's host."""
    token_file: Path | None = None
    """File holding this site's token at the upstream (a file, not a flag: a token on the
    command line is visible to every user of the host in the process list)."""
    client_id: str = ""
    """This site's client id at the upstream; empty: the id its credential names (needed only
    when the upstream runs with ``auth = "none"``)."""
    insecure: bool = False
    """Allow a plaintext connection to a non-loopback upstream (its token travels in clear)."""
    call_timeout: float = 30.0
    """Seconds one call to the upstream may take (a download: on top of its long-poll), plus,
    for a call that moves a model, the model's bytes at ``min_transfer_rate``."""
    min_transfer_rate: float = DEFAULT_MIN_TRANSFER_RATE
    """Bytes per second a model transfer to or from the upstream is given at least: an
    upload of ``n`` bytes may take ``call_timeout + n / min_transfer_rate`` seconds, and so
    may a download once its header has said ``n`` (1 MB/s by default: lower it for a slower
    link; a transfer cut off is retried from its first byte)."""
    poll: float = 20.0
    """Seconds one long-poll for a new upstream version lasts. Between two, the site also
    asks the upstream's status; the calls keep the site from expiring at the upstream (its
    ``client_timeout``, 300 s by default, must be longer than this)."""
    retry_max_delay: float = 30.0
    """Longest pause between two attempts while the upstream is unreachable (the site keeps
    trying, logging ``upstream_unreachable`` at each failure, and serves its robots the last
    version it has meanwhile)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        split = split_host_port(self.address)
        require(split is not None, "upstream.address", "must be HOST:PORT", self.address)
        for name in ("call_timeout", "poll", "retry_max_delay", "min_transfer_rate"):
            require_positive(f"upstream.{name}", getattr(self, name))
        if self.client_id:
            require(is_valid_id(self.client_id), "upstream.client_id", f"must be {ID_RULE}", "")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("upstream tls_cert and tls_key go together: give both or neither")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ValueError("upstream tls_cert (mTLS) needs tls_ca, the upstream server's CA")
        plaintext = split is not None and self.tls_ca is None and not is_loopback(split[0])
        if plaintext and not self.insecure:
            raise ValueError(
                f"refusing a plaintext connection to upstream {self.address}: give the "
                "upstream's CA (--upstream-tls-ca), or insecure = true in [upstream] to "
                "accept that anyone on the network can read the models and the token"
            )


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
    sample: int | float | None = None
    """Client sampling (``fedserver.sampling``): each synchronous round trains this many of
    the available robots (an integer >= 1), or this fraction of them (a float in (0, 1],
    rounded up); the others wait for the next round. None (the default): every registered
    robot takes part. ``1.0`` samples every *available* robot (only the availability filter).
    Asynchronous strategies refuse it."""
    sample_seed: int = 0
    """Seed of the sampling draw: round r's cohort is a function of (seed, r, robot ids)."""
    min_battery: float = 0.2
    """With ``sample``: a robot reporting ``battery`` (a fraction) below this is not sampled
    (0 turns the check off)."""
    state_dir: Path = Path("state")
    """Directory of the durable state (SQLite + model files); created if missing."""
    initial_model: Path | None = None
    """An ``.npz`` of named float arrays to start from; without it an operator credential
    uploads version 0 (a robot never may)."""
    max_upload_bytes: int = 1024 * _MB
    """Largest update payload accepted."""
    chunk_bytes: int = _MB
    """Size of the data chunks the server streams (clients are told to use the same);
    64 KiB .. 8 MiB."""
    clip_norm: float | None = None
    """If set, every update's delta is scaled down to at most this global L2 norm."""
    norm_bound: float = 3.0
    """Adaptive bound on every update: a delta longer than this multiple of the (lower)
    median of the non-zero delta norms of the round and of the last ``norm_bound_window``
    accepted updates is scaled down to it. 0 turns it off (logged as a warning). SECURITY.md
    says why 3."""
    norm_bound_window: int = 16
    """Accepted (non-zero) update norms remembered for the bound's median: enough for a
    robust median when a batch is small (asynchronous strategies), few enough to follow the
    shrinking updates of a converging model within a few rounds."""
    max_num_samples: int = 1_000_000
    """Largest ``num_samples`` an update may claim (sample-weighted strategies trust it up to
    here). 25x the paper's largest round (200 episodes of at most 200 steps); a robot at 20 Hz
    needs 14 h for a million steps."""
    max_wait: float = 30.0
    """Longest a download long-poll is held before answering NotModified."""
    sync_updates: bool = False
    """``false`` (the default): group commit. An accepted update is written (file and row) as
    it arrives and handed to the kernel before it is acknowledged, with no fsync; each new
    version is fsynced before it is published, together with every update acknowledged
    before it. ``true``: every update is also fsynced before it is acknowledged.

    What survives, either way: a SIGKILL (or any crash of the server process) at any moment
    loses nothing acknowledged. A power cut or kernel crash loses no published version and
    nothing acknowledged before the last published version; with group commit it may lose
    updates acknowledged since then, which their robots still hold and send again (a robot
    keeps its update until it sees a version published after the acknowledgement; the server
    takes the re-sent update as new). So nothing acknowledged is lost while the robot that
    sent it lives; ``true`` also covers a robot that dies in the same power cut. The fsync of
    each update was most of a large upload's time on this project's disk (BENCHMARKS.md)."""
    keep_versions: int = 8
    """Model files kept on disk (older ones are pruned; their metadata stays)."""
    reset_strategy_state: bool = False
    """At start, when the newest version's strategy state was written by a strategy whose
    state means something else (another server optimiser, e.g. fedadam then fedavg, or adam
    then yogi): ``false`` (the default) refuses to start, naming both; ``true`` keeps that
    version's weights and starts the configured strategy's state from zero. Until the next
    version is published the old state stays the newest on disk, so a restart in between
    needs it again."""
    metrics_port: int | None = None
    """Serve Prometheus metrics on 127.0.0.1:PORT when set."""
    log_format: str = "text"
    """``text`` (key=value) or ``json`` log lines."""
    tls_cert: Path | None = None
    """PEM certificate chain of the server (``fedserver certs init``); with ``tls_key``."""
    tls_key: Path | None = None
    """PEM private key of ``tls_cert``."""
    client_ca: Path | None = None
    """PEM CA that robot certificates must be signed by (mTLS; identity = subject CN)."""
    auth: Literal["mtls", "token", "none"] | None = None
    """``mtls`` (the default with ``client_ca``), ``token`` (the default otherwise: per-robot
    tokens from ``fedserver robots add``) or ``none`` (anyone is whoever they claim)."""
    insecure: bool = False
    """Allow plaintext or ``auth = "none"`` on a non-loopback address (logged loudly)."""
    limits: Limits = field(default_factory=Limits)
    """Resource limits ([limits] in TOML)."""
    upstream: UpstreamConfig | None = None
    """The server this one is a site of ([upstream] in TOML); None: a standalone server."""

    @property
    def auth_mode(self) -> str:
        return self.auth or ("mtls" if self.client_ca is not None else "token")

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @property
    def loopback(self) -> bool:
        """Whether ``listen`` binds only the loopback interface."""
        return is_loopback(self.listen.rpartition(":")[0])

    def __post_init__(self) -> None:
        check_field_types(self)
        require(
            split_host_port(self.listen) is not None, "listen", "must be HOST:PORT", self.listen
        )
        for name in ("min_clients", "rounds", "max_upload_bytes", "chunk_bytes", "keep_versions"):
            value = getattr(self, name)
            require(value >= 1, name, "must be a positive integer", value)
        for name in ("round_deadline", "max_wait"):
            value = getattr(self, name)
            require(value > 0, name, "must be a positive number of seconds", value)
        require(
            MIN_CHUNK_BYTES <= self.chunk_bytes <= MAX_CHUNK_BYTES,
            "chunk_bytes",
            f"must be {MIN_CHUNK_BYTES} (64 KiB) .. {MAX_CHUNK_BYTES} (8 MiB)",
            self.chunk_bytes,
        )
        if self.clip_norm is not None:
            require(self.clip_norm > 0, "clip_norm", "must be positive", self.clip_norm)
        if self.metrics_port is not None:
            port_ok = 0 <= self.metrics_port <= 65535
            require(port_ok, "metrics_port", "must be 0..65535", self.metrics_port)
        require_choice("log_format", self.log_format, ("text", "json"))
        self._check_sampling()
        if self.upstream is not None and self.initial_model is not None:
            raise ValueError(
                "a site server (upstream) takes its model from upstream: drop initial_model"
            )
        self._check_trust()
        self._check_transport()

    def _check_sampling(self) -> None:
        if self.sample is not None:
            check_sample(self.sample)
            require(
                not isinstance(self.sample, int) or self.sample >= self.min_clients,
                "sample",
                f"must be >= min_clients ({self.min_clients}): a round of fewer robots "
                "never closes",
                self.sample,
            )
        require(
            0 <= self.sample_seed < 1 << 63,
            "sample_seed",
            "must be in 0..2**63-1",
            self.sample_seed,
        )
        require(
            0 <= self.min_battery <= 1, "min_battery", "is a fraction in [0, 1]", self.min_battery
        )

    def _check_trust(self) -> None:
        bound = self.norm_bound
        require(
            bound == 0 or bound >= 1,
            "norm_bound",
            "is a multiple of the median norm: use 0 (off) or >= 1",
            bound,
        )
        require(
            self.norm_bound_window >= 1,
            "norm_bound_window",
            "must be a positive integer",
            self.norm_bound_window,
        )
        cap = self.max_num_samples
        require(
            1 <= cap < 1 << 63, "max_num_samples", "must be a positive integer below 2**63", cap
        )

    def _check_transport(self) -> None:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: give both or neither")
        if self.client_ca is not None and self.tls_cert is None:
            raise ValueError("client_ca (mTLS) needs tls_cert and tls_key")
        if self.auth == "mtls" and self.client_ca is None:
            raise ValueError("auth = 'mtls' needs client_ca (the CA robot certificates come from)")
        if self.auth in ("token", "none") and self.client_ca is not None:
            raise ValueError(
                f"client_ca given: robots authenticate by certificate, not {self.auth}"
            )
        if not self.loopback and not self.insecure:
            if not self.tls:
                raise ValueError(
                    f"refusing to listen on {self.listen} in plaintext: anyone on the network "
                    "could read the models and the robots' tokens. Give tls_cert and tls_key "
                    "(fedserver certs init), or insecure = true (--insecure) to accept that"
                )
            if self.auth_mode == "none":
                raise ValueError(
                    f"refusing auth = 'none' on {self.listen}: anyone on the network could "
                    "upload as any robot; use tokens or mTLS, or insecure = true (--insecure)"
                )


_SECTIONS = ("server", "strategy", "limits", "upstream")
_SERVER_KEYS = {f.name for f in fields(ServerConfig)} - {
    "strategy",
    "strategy_params",
    "limits",
    "upstream",
}
_LIMIT_KEYS = {f.name for f in fields(Limits)}
_UPSTREAM_KEYS = {f.name for f in fields(UpstreamConfig)}
_UPSTREAM_PATHS = ("tls_ca", "tls_cert", "tls_key", "token_file")
_TOML_ALIASES = {"max_upload_mb": "max_upload_bytes"}
_PATH_KEYS = ("state_dir", "initial_model", "tls_cert", "tls_key", "client_ca")


def load_toml(path: Path) -> dict[str, Any]:
    """Read a server TOML file into ``ServerConfig`` keyword arguments (errors name the key)."""
    data = read_toml(path)
    unknown_sections = set(data) - set(_SECTIONS)
    if unknown_sections:
        raise ValueError(
            f"{path}: unknown section(s) {sorted(unknown_sections)}; "
            "expected [server], [limits], [strategy] and [upstream]"
        )
    for name in _SECTIONS:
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
        if target in _PATH_KEYS and isinstance(value, str):
            value = (
                (path.parent / value).resolve() if not Path(value).is_absolute() else Path(value)
            )
        kwargs[target] = value
    limits = dict(data.get("limits", {}))
    unknown = sorted(set(limits) - _LIMIT_KEYS)
    if unknown:
        raise ValueError(
            f"{path}: unknown key(s) [limits].{', '.join(unknown)}; "
            f"valid keys: {sorted(_LIMIT_KEYS)}"
        )
    if limits:
        try:
            kwargs["limits"] = Limits(**limits)
        except ValueError as exc:
            raise ValueError(f"{path}: [limits]: {exc}") from exc
    strategy = dict(data.get("strategy", {}))
    if "name" in strategy:
        if not isinstance(strategy["name"], str):
            raise ValueError(f"{path}: [strategy].name must be a string, got {strategy['name']!r}")
        kwargs["strategy"] = strategy.pop("name")
    kwargs["strategy_params"] = strategy
    if "upstream" in data:
        kwargs["upstream"] = _upstream_table(path, data["upstream"])
    return kwargs


def _upstream_table(path: Path, table: Mapping[str, Any]) -> dict[str, Any]:
    """The ``[upstream]`` table as ``UpstreamConfig`` keyword arguments (paths resolved
    relative to the file); built into the config by :func:`build_config`, after the flags."""
    unknown = sorted(set(table) - _UPSTREAM_KEYS)
    if unknown:
        raise ValueError(
            f"{path}: unknown key(s) [upstream].{', '.join(unknown)}; "
            f"valid keys: {sorted(_UPSTREAM_KEYS)}"
        )
    out = dict(table)
    for key in _UPSTREAM_PATHS:
        value = out.get(key)
        if isinstance(value, str) and not Path(value).is_absolute():
            out[key] = (path.parent / value).resolve()
    return out


def build_config(path: Path | None, overrides: Mapping[str, Any]) -> ServerConfig:
    """TOML values (if a file is given) overridden by explicit flag values (not None).

    Every error is a ``ValueError``; one about a value from the file names the file and its
    section (``server.toml: [server]: rounds must be ...``). The strategy and its parameters
    are checked here too (by building the strategy once), so a bad one fails before serving.
    """
    from_file: dict[str, Any] = load_toml(path) if path is not None else {}
    file_params = dict(from_file.pop("strategy_params", {}))
    flags = {
        k: v
        for k, v in overrides.items()
        if k not in ("strategy_params", "upstream") and v is not None
    }
    flag_params = dict(overrides.get("strategy_params") or {})
    upstream = _upstream(path, from_file.pop("upstream", {}), overrides.get("upstream") or {})
    if upstream is not None:
        flags["upstream"] = upstream
    try:  # one construction from both: a flag may resolve a file value (e.g. --insecure)
        config = ServerConfig(**{**from_file, **flags}, strategy_params=file_params | flag_params)
    except (TypeError, ValueError) as exc:
        if path is not None and _fails_alone(from_file, file_params, str(exc)):
            raise ValueError(f"{path}: [server]: {exc}") from exc
        raise ValueError(str(exc)) from exc
    try:
        strategy = make_strategy(config.strategy, config.strategy_params)
    except ValueError as exc:
        from_toml = "strategy" in from_file and "strategy" not in flags
        if path is not None and (from_toml or set(file_params) - set(flag_params)):
            raise ValueError(f"{path}: [strategy]: {exc}") from exc
        raise
    check_sampling_strategy(config, strategy)
    check_site_strategy(config, strategy)
    return config


def check_sampling_strategy(config: ServerConfig, strategy: Strategy) -> None:
    """Client sampling picks the robots of a synchronous round; an asynchronous strategy has
    no rounds to pick for, so ``sample`` with one is an error (not silently ignored). A
    cohort of K robots must also be a batch the strategy's rule can aggregate (Krum needs
    2f + 3 updates, trimmed means enough to trim)."""
    if config.sample is None:
        return
    if not strategy.synchronous:
        raise ValueError(
            f"sample: strategy {config.strategy!r} is asynchronous (every update is applied as "
            "it arrives); client sampling (--sample) works with synchronous strategies only"
        )
    aggregator = getattr(strategy, "aggregator", None)
    needed = int(aggregator.min_updates()) if aggregator is not None else 1
    if isinstance(config.sample, int) and config.sample < needed:
        raise ValueError(
            f"sample = {config.sample} robots per round is too few for strategy "
            f"{config.strategy!r}: its aggregator {aggregator!r} needs at least {needed} "
            "updates per round"
        )


def check_site_strategy(config: ServerConfig, strategy: Strategy) -> None:
    """A site server (``upstream``) closes one round per upstream version and sends it as
    one update, then takes no more until the next version: with an asynchronous strategy
    (FedAsync, FedBuff) that round is its first ``buffer_size`` updates, and every other
    robot's update until the next upstream version would be refused. So a site needs a
    synchronous strategy; its *upstream* may be asynchronous."""
    if config.upstream is not None and not strategy.synchronous:
        raise ValueError(
            f"strategy {config.strategy!r} is asynchronous; a site server (upstream) needs a "
            "synchronous strategy (fedavg, median, ...): it closes one round of its robots "
            "per upstream version and sends it as one update, so an asynchronous rule would "
            "count its first buffer_size updates and refuse the rest. The upstream (global) "
            "server may run an asynchronous strategy"
        )


def _upstream(
    path: Path | None, from_file: Mapping[str, Any], flags: Mapping[str, Any]
) -> UpstreamConfig | None:
    """``[upstream]`` overridden key by key by the ``--upstream*`` flags (None: no upstream)."""
    merged = {**from_file, **{k: v for k, v in flags.items() if v is not None}}
    if not merged:
        return None
    if "address" not in merged:
        where = f"{path}: [upstream]" if from_file and path is not None else "--upstream-*"
        raise ValueError(f"{where}: the upstream's address is missing (--upstream HOST:PORT)")
    try:
        return UpstreamConfig(**merged)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: [upstream]: {exc}" if from_file and path else str(exc)) from exc


def _fails_alone(from_file: dict[str, Any], params: dict[str, Any], message: str) -> bool:
    """Whether the file's values by themselves fail with ``message`` (to name the file)."""
    try:
        ServerConfig(**from_file, strategy_params=params)
    except (TypeError, ValueError) as exc:
        return str(exc) == message
    return False
