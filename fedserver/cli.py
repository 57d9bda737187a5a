"""``fedserver``: run the federation server (and ``fedserver certs|robots ...``, see
``fedserver.admin``, to provision the fleet's credentials).

Every flag but ``--port-file``, ``--exit-when-done`` and ``--tensorboard`` has a TOML
equivalent (``--config FILE``, see ``fedserver.config``); flags win.
Stops gracefully on SIGINT/SIGTERM: the health service turns NOT_SERVING, in-flight calls get
a grace period, and the state directory is left consistent (it always is, even after SIGKILL).
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy loads: on a host whose cores are busy (robots, other
# services) OpenBLAS worker threads made Krum / Bulyan / geometric median 5-15x slower.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from fedrl.files import write_atomic
from fedrl.memory import tune_gc, tune_malloc
from fedrl.options import parse_key_value
from fedserver.config import FileOptionError, ServerConfig, build_config
from fedserver.coordinator import Coordinator, load_initial_model
from fedserver.logfmt import configure, log_event
from fedserver.mounts import mount_of
from fedserver.sampling import parse_sample
from fedserver.store import Arrays, StateStore
from fedserver.strategies import describe_strategies, make_strategy, parameter_help

log = logging.getLogger("fedserver")


def _key_value(text: str) -> tuple[str, str]:
    try:
        return parse_key_value(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _sample(text: str) -> int | float:
    try:
        return parse_sample(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fedserver",
        description="Federation server for fleets of Double-DQN robots (gRPC, asyncio).",
        epilog="Credentials: fedserver certs init|robot ... (a private CA for mTLS), fedserver "
        "robots add|revoke|list ... (per-robot tokens); see their --help and SECURITY.md.",
    )
    p.add_argument("--config", type=Path, help="TOML file with [server] and [strategy] sections")
    p.add_argument("--listen", help="HOST:PORT to bind (default 127.0.0.1:50051; port 0 = any)")
    p.add_argument(
        "--strategy", help="aggregation strategy (default fedavg; see --list-strategies)"
    )
    p.add_argument(
        "-S",
        "--strategy-param",
        action="append",
        type=_key_value,
        default=[],
        metavar="KEY=VALUE",
        help="a strategy parameter, e.g. -S weighted=true (repeatable)",
    )
    p.add_argument("--min-clients", type=int, help="updates a round needs to close (default 1)")
    p.add_argument("--rounds", type=int, help="global versions to produce (default 4)")
    p.add_argument("--round-deadline", type=float, help="seconds per round (default 600)")
    p.add_argument(
        "--sample",
        type=_sample,
        metavar="K|FRACTION",
        help="each synchronous round trains K sampled robots (an integer), or this fraction of "
        "the available ones (e.g. 0.3, rounded up); the others wait (default: all robots)",
    )
    p.add_argument("--sample-seed", type=int, help="seed of the per-round draw (default 0)")
    p.add_argument(
        "--min-battery",
        type=float,
        help="with --sample: robots reporting a battery fraction below this are not sampled "
        "(default 0.2)",
    )
    p.add_argument("--state-dir", type=Path, help="durable state directory (default ./state)")
    p.add_argument("--initial-model", type=Path, help=".npz of the initial global model")
    p.add_argument(
        "--reset-strategy-state",
        action="store_true",
        default=None,
        help="if the state dir's server-optimiser state is another strategy's, keep its "
        "newest weights and start this strategy's state from zero (default: refuse to start)",
    )
    p.add_argument("--max-upload-mb", type=float, help="largest accepted update (default 1024)")
    p.add_argument("--clip-norm", type=float, help="L2 bound applied to every update's delta")
    p.add_argument(
        "--norm-bound",
        type=float,
        help="bound every update's delta to this multiple of the median update norm "
        "(default 3; 0 turns it off)",
    )
    p.add_argument(
        "--max-num-samples", type=int, help="largest num_samples an update may claim (1e6)"
    )
    p.add_argument("--tls-cert", type=Path, help="server certificate (PEM; fedserver certs init)")
    p.add_argument("--tls-key", type=Path, help="its private key (PEM)")
    p.add_argument("--client-ca", type=Path, help="CA of the robots' certificates: mTLS")
    p.add_argument(
        "--auth",
        choices=["mtls", "token", "none"],
        help="how robots authenticate (default: mtls with --client-ca, else tokens from "
        "`fedserver robots add`); none: whoever they claim (experiments only)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        default=None,
        help="allow plaintext (or --auth none) on a non-loopback address; logged loudly",
    )
    p.add_argument(
        "--sync-updates",
        action=argparse.BooleanOptionalAction,
        help="fsync every update before acknowledging it; the default (--no-sync-updates) "
        "group-commits updates with the next version (see sync_updates in the README)",
    )
    p.add_argument("--metrics-port", type=int, help="serve Prometheus metrics on 127.0.0.1:PORT")
    p.add_argument("--tensorboard", type=Path, help="per-round TensorBoard scalars into DIR")
    p.add_argument("--log-format", choices=["text", "json"], help="log line format (stderr)")
    p.add_argument("--port-file", type=Path, help="write the bound port here once serving")
    p.add_argument(
        "--exit-when-done",
        action="store_true",
        help="exit once the run is complete and every client has left",
    )
    p.add_argument("--list-strategies", action="store_true", help="print strategies and exit")
    _add_upstream_flags(p)
    return p


def _add_upstream_flags(p: argparse.ArgumentParser) -> None:
    """The site options (``fedserver.upstream``); ``[upstream]`` in TOML, key by key."""
    g = p.add_argument_group(
        "sites",
        "run as a site of another server: aggregate this server's robots, send the "
        "result upstream as one update, serve the upstream's versions (README: Sites)",
    )
    g.add_argument("--upstream", metavar="HOST:PORT", help="the upstream (global) server")
    g.add_argument(
        "--upstream-tls-ca", type=Path, metavar="PEM", help="CA of the upstream's certificate"
    )
    g.add_argument(
        "--upstream-tls-cert", type=Path, metavar="PEM", help="this site's certificate there (mTLS)"
    )
    g.add_argument("--upstream-tls-key", type=Path, metavar="PEM", help="its private key")
    g.add_argument(
        "--upstream-token-file",
        type=Path,
        metavar="FILE",
        help="file holding this site's token at the upstream (`fedserver robots add SITE` there)",
    )
    g.add_argument(
        "--upstream-id",
        metavar="ID",
        help="this site's client id upstream (default: its credential's)",
    )


def _upstream_overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "address": args.upstream,
        "tls_ca": args.upstream_tls_ca,
        "tls_cert": args.upstream_tls_cert,
        "tls_key": args.upstream_tls_key,
        "token_file": args.upstream_token_file,
        "client_id": args.upstream_id,
    }


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    overrides: dict[str, Any] = {
        "listen": args.listen,
        "strategy": args.strategy,
        "min_clients": args.min_clients,
        "rounds": args.rounds,
        "round_deadline": args.round_deadline,
        "sample": args.sample,
        "sample_seed": args.sample_seed,
        "min_battery": args.min_battery,
        "state_dir": args.state_dir,
        "initial_model": args.initial_model,
        "reset_strategy_state": args.reset_strategy_state,
        "max_upload_bytes": None if args.max_upload_mb is None else int(args.max_upload_mb * 2**20),
        "clip_norm": args.clip_norm,
        "norm_bound": args.norm_bound,
        "max_num_samples": args.max_num_samples,
        "tls_cert": args.tls_cert,
        "tls_key": args.tls_key,
        "client_ca": args.client_ca,
        "auth": args.auth,
        "insecure": args.insecure,
        "sync_updates": args.sync_updates,
        "metrics_port": args.metrics_port,
        "log_format": args.log_format,
        "strategy_params": dict(args.strategy_param),
        "upstream": _upstream_overrides(args),
    }
    return build_config(args.config, overrides)


def _option(args: argparse.Namespace | None, key: str) -> str:
    """How the user gave ``key``: its flag, or its TOML key in the ``--config`` file."""
    if args is None or getattr(args, key, None) is not None or args.config is None:
        return "--" + key.replace("_", "-")
    return f"{args.config}: [server]: {key}"


def _file_error(args: argparse.Namespace, exc: FileOptionError) -> str:
    return f"{_option(args, exc.key)} {exc.path}: {exc.reason}"


def _check_files(config: ServerConfig) -> Arrays | None:
    """The TLS files and the initial model checked (the model read), before the state
    directory is opened: ``FileOptionError`` if one cannot be used."""
    if config.tls:
        from fedserver.transport import check_tls_files

        check_tls_files(config)
    return None if config.initial_model is None else load_initial_model(config.initial_model)


def _note_small_pages(state_dir: str | os.PathLike[str]) -> None:
    """Say so when the state dir is a tmpfs in 4 KiB pages: every update's file then costs
    ~2x what it does on ext4 and ~4x what it does on a tmpfs with huge pages
    (:mod:`fedserver.mounts`)."""
    mount = mount_of(state_dir)
    if mount is not None and mount.small_pages:
        log_event(
            log,
            "state_dir_small_pages",
            state_dir=str(state_dir),
            mount=mount.describe(),
            note="a tmpfs in 4 KiB pages makes each update's file slower to write and read "
            "than on ext4; mount it with -o huge=within_size (see the README)",
        )


async def run(
    config: ServerConfig,
    *,
    port_file: Path | None = None,
    exit_when_done: bool = False,
    initial_model: Arrays | None = None,
    args: argparse.Namespace | None = None,
) -> None:
    """Serve until SIGINT/SIGTERM (or, with ``exit_when_done``, until the run is finished).
    ``initial_model``: ``config.initial_model``'s arrays, if already read; ``args``: the
    command line, to name its options in errors."""
    from fedserver.metrics import Metrics
    from fedserver.transport import serve

    strategy = make_strategy(config.strategy, config.strategy_params)
    metrics = None
    if config.metrics_port is not None:
        try:
            metrics = Metrics(config.metrics_port)
        except OSError as exc:
            raise OSError(
                f"cannot listen on 127.0.0.1:{config.metrics_port} for "
                f"{_option(args, 'metrics_port')} (address in use or not available)"
            ) from exc
    store = StateStore(config.state_dir, sync_updates=config.sync_updates)
    _note_small_pages(config.state_dir)
    coordinator = Coordinator(config, strategy, store, metrics=metrics, initial_model=initial_model)
    upstream = None
    if config.upstream is not None:  # a site server (fedserver.upstream)
        from fedserver.upstream import Upstream

        upstream = Upstream(config.upstream, config.state_dir)
        upstream.attach(coordinator)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await coordinator.start()
    tune_gc()  # (fedrl.memory: what is loaded now frozen, the collector's passes spaced out)

    def ready(port: int) -> None:
        log_event(
            log,
            "serving",
            listen=config.listen,
            port=port,
            strategy=config.strategy,
            rounds=coordinator.config.rounds,  # (a site's: its upstream's)
            min_clients=config.min_clients,
            sample="-" if config.sample is None else config.sample,
            tls="mtls" if config.client_ca else ("tls" if config.tls else "off"),
            auth=config.auth_mode,
            metrics_port=metrics.port if metrics else "-",
            upstream=config.upstream.address if config.upstream else "-",
        )
        if port_file is not None:  # whoever polls for it never reads a half-written file
            write_atomic(port_file, lambda f: f.write(f"{port}\n".encode()), sync=False)

    server = await serve(coordinator, config.listen, metrics=metrics, on_ready=ready)
    if upstream is not None:
        await upstream.start()
    try:
        while not stop.is_set():
            if (
                exit_when_done
                and coordinator.run_complete
                and coordinator.status().registered_clients == 0
            ):
                log_event(log, "run_finished", version=coordinator.version)
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=0.5)
    finally:
        log_event(log, "stopping", version=coordinator.version)
        if upstream is not None:
            await upstream.close()
        await server.stop(grace=3.0)
        await coordinator.close()
        store.close()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    tune_malloc()  # (fedrl.memory: freed messages reused, not faulted in again)
    if argv and argv[0] in ("certs", "robots"):
        from fedserver.admin import main as admin_main

        return admin_main(argv)
    args = build_parser().parse_args(argv)
    if args.list_strategies:
        for name, text in describe_strategies().items():
            print(f"{name:14s} {text}")
        print("\nparameters (-S NAME=VALUE, or NAME = VALUE in [strategy]):")
        for name, text in parameter_help().items():
            print(f"  {name:14s} {text}")
        return 0
    try:
        config = config_from_args(args)  # builds the strategy once: bad parameters fail here
    except ValueError as exc:
        print(f"fedserver: error: {exc}", file=sys.stderr)
        return 2
    if config.upstream is not None:
        from fedserver.upstream import read_credentials

        try:
            read_credentials(config.upstream)  # unreadable files fail here, before serving
        except ValueError as exc:
            print(f"fedserver: error: {exc}", file=sys.stderr)
            return 2
    try:
        initial_model = _check_files(config)
    except FileOptionError as exc:
        print(f"fedserver: error: {_file_error(args, exc)}", file=sys.stderr)
        return 2
    configure(config.log_format)
    tracking = None
    if args.tensorboard is not None:  # per-round scalars from the log events (fedserver.tracking)
        from fedserver.tracking import attach

        try:
            tracking = attach(args.tensorboard)
        except ValueError as exc:
            print(f"fedserver: error: {exc}", file=sys.stderr)
            return 2
    try:
        asyncio.run(
            run(
                config,
                port_file=args.port_file,
                exit_when_done=args.exit_when_done,
                initial_model=initial_model,
                args=args,
            )
        )
    except (OSError, RuntimeError) as exc:
        print(f"fedserver: error: {exc}", file=sys.stderr)
        return 1
    finally:
        if tracking is not None:
            tracking.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
