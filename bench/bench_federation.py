"""Benchmark of the federation core; prints its figures (it asserts nothing).

1. FedAvg of K updates of N float32 parameters vs a memory-bandwidth baseline on the same
   arrays (an in-place ``acc += a`` over the K arrays). Target: within 2x of the baseline.
2. Upload and download throughput of a 10M-parameter model over loopback gRPC, with the server
   in its own process, three ways: state dir on disk under the default durability (group
   commit: updates are fsynced with the next version), on disk with ``--sync-updates`` (an
   fsync per update before its ack), and on tmpfs (the transport alone). Targets: upload +
   download >= 1 GB/s on tmpfs, >= 800 MB/s on disk under the default. Each way is measured
   twice: cold (uploads into one open round: every update is a new file, as in a server's
   first round) and in steady state (rounds of 5 robots that each download the new version
   and upload: from the second round on, an update overwrites a file the round before left,
   as in every round after a server's first). Figures are medians of a run's transfers.
3. Per-round overhead of a no-compute synchronous round: 10 clients, a 1M-parameter model.

Robots authenticate with tokens (the server's default); the operator uploads the initial model.

Run: ``python bench/bench_federation.py [--quick] [--only fedavg|transfer|rounds]
[--tmpfs DIR]``. The tmpfs way uses ``/dev/shm`` unless ``--tmpfs`` names another; its
mount's ``huge=`` option is printed with it (README: a tmpfs state dir wants huge pages).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import platform
import resource
import statistics
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
from benchlib import (
    OPERATOR,
    ServerProcess,
    flat_model,
    machine_speed,
    provision_tokens,
    token_credentials,
)

from fedclient.client import FederationClient
from fedrl.memory import tune_malloc
from fedserver.mounts import mount_of

ROOT = Path(__file__).resolve().parent.parent


def bench_fedavg(k: int, n: int, repeats: int) -> None:
    """FedAvg vs the in-place-sum baseline (the measurement lives in bench_strategies)."""
    from bench_strategies import measure_fedavg  # bench/ is on sys.path when run as a script

    t = measure_fedavg(k=k, n=n, repeats=repeats)
    print(f"\n[1] FedAvg of K={k} updates x {n:,} float32 ({k * n * 4 / 2**20:.0f} MiB read)")
    rows = [
        ("baseline in-place sum", t["baseline_s"]),
        ("fedavg uniform", t["uniform_s"]),
        ("fedavg weighted", t["weighted_s"]),
        ("FedAvg strategy step", t["strategy_s"]),
    ]
    for label, seconds in rows:
        print(
            f"    {label:24s} {seconds * 1e3:8.2f} ms   {seconds / t['baseline_s']:5.2f}x baseline"
        )


def _clients(
    server: ServerProcess, ids: list[str]
) -> tuple[list[FederationClient], FederationClient]:
    """Robots with tokens issued in the server's state dir, and the operator's client."""
    tokens = provision_tokens(server.state_dir, ids)
    robots = [
        FederationClient(server.target, cid, credentials=token_credentials(tokens[cid]))
        for cid in ids
    ]
    operator = FederationClient(
        server.target, OPERATOR, credentials=token_credentials(tokens[OPERATOR])
    )
    return robots, operator


@contextlib.asynccontextmanager
async def _federation(
    model: dict[str, np.ndarray],
    state_root: str | None,
    rounds: int,
    min_clients: int,
    ids: list[str],
    *extra: str,
) -> AsyncIterator[tuple[ServerProcess, list[FederationClient]]]:
    """A server in its own process (state dir under ``state_root``), ``ids`` joined as robots,
    ``model`` published as version 0; the robots are closed and the server stopped after."""
    with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory(dir=state_root) as st:
        server = ServerProcess(
            Path(tmp),
            "--rounds",
            str(rounds),
            "--min-clients",
            str(min_clients),
            "--max-upload-mb",
            "4096",
            *extra,
            state_dir=Path(st),
        )
        try:
            clients, operator = _clients(server, ids)
            for c in clients:
                await c.join()
            await operator.push(model, base_version=-1, num_samples=0, initial=True)
            await operator.close()
            yield server, clients
            for c in clients:
                await c.close()
        finally:
            server.stop()


async def bench_transfer(
    params: int, repeats: int, state_root: str | None, label: str, *extra: str
) -> None:
    model = flat_model(params)
    nbytes = sum(a.nbytes for a in model.values())
    ids = [f"c{i}" for i in range(repeats + 1)]
    async with _federation(model, state_root, 1000, repeats + 2, ids, *extra) as (server, clients):
        await clients[0].pull(-1)  # warm up the channel
        cpu = [(server.cpu_now(), time.process_time())]
        faults = [(server.faults_now(), _faults())]
        downs: list[float] = []
        ups: list[float] = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            got = await clients[0].pull(-1)
            downs.append(time.perf_counter() - t0)
            assert got is not None
        cpu.append((server.cpu_now(), time.process_time()))
        faults.append((server.faults_now(), _faults()))
        for c in clients[1:]:
            t0 = time.perf_counter()
            await c.push(model, base_version=0, num_samples=1)
            ups.append(time.perf_counter() - t0)
        cpu.append((server.cpu_now(), time.process_time()))
        faults.append((server.faults_now(), _faults()))
    mb = nbytes / 1e6
    print(f"\n[2] Transfer of a {params:,}-parameter model ({mb:.0f} MB) over loopback, {label}")
    print("    cold: uploads into one open round (each a new file)")
    _print_pair(mb, statistics.median(downs), statistics.median(ups))
    (s0, c0), (s1, c1), (s2, c2) = cpu
    print(
        f"    CPU per transfer    download: server {(s1 - s0) / repeats * 1e3:.0f} ms, robot "
        f"{(c1 - c0) / repeats * 1e3:.0f} ms; upload: server {(s2 - s1) / repeats * 1e3:.0f} ms, "
        f"robot {(c2 - c1) / repeats * 1e3:.0f} ms"
    )
    (s0, c0), (s1, c1), (s2, c2) = faults
    print(
        f"    page faults         download: server {(s1 - s0) // repeats}, robot "
        f"{(c1 - c0) // repeats}; upload: server {(s2 - s1) // repeats}, robot "
        f"{(c2 - c1) // repeats}"
    )


def _print_pair(mb: float, down: float, up: float) -> None:
    print(f"    download            {down * 1e3:8.1f} ms   {mb / down:7.0f} MB/s")
    print(f"    upload              {up * 1e3:8.1f} ms   {mb / up:7.0f} MB/s")
    print(f"    upload + download   {(up + down) * 1e3:8.1f} ms   {2 * mb / (up + down):7.0f} MB/s")


async def bench_steady(
    params: int, robots: int, rounds: int, state_root: str | None, *extra: str
) -> None:
    """A robot's transfers in steady state: ``rounds`` rounds of ``robots`` robots, each
    downloading the new version and uploading its update in turn. Times every download and
    every upload that does not close its round (the closing one waits for the aggregation and
    the commit, which [3] measures), from the second round on: the store then writes each
    update over a file the round before left (its spares)."""
    model = flat_model(params)
    nbytes = sum(a.nbytes for a in model.values())
    ids = [f"s{i}" for i in range(robots)]
    async with _federation(model, state_root, rounds + 1, robots, ids, *extra) as (_, clients):
        downs: list[float] = []
        ups: list[float] = []
        closing: list[float] = []
        for version in range(rounds):
            for i, c in enumerate(clients):
                t0 = time.perf_counter()
                got = await c.pull(-1)
                t1 = time.perf_counter()
                assert got is not None and got.version == version
                await c.push(model, base_version=version, num_samples=1)
                t2 = time.perf_counter()
                del got
                if version > 0:
                    downs.append(t1 - t0)
                    (closing if i == robots - 1 else ups).append(t2 - t1)
    print(
        f"    steady state: {robots} robots, rounds 2..{rounds} (an update overwrites a file of "
        "the round before)"
    )
    _print_pair(nbytes / 1e6, statistics.median(downs), statistics.median(ups))
    print(
        f"    the upload closing each round, with its aggregation and commit: "
        f"{statistics.median(closing) * 1e3:.0f} ms"
    )


def _faults() -> int:
    """This process's minor page faults so far."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


async def bench_rounds(clients_n: int, params: int, rounds: int) -> None:
    model = flat_model(params)
    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(
            Path(tmp), "--rounds", str(rounds + 1), "--min-clients", str(clients_n)
        )
        try:
            clients, operator = _clients(server, [f"r{i}" for i in range(clients_n)])
            for c in clients:
                await c.join()
            await operator.push(model, base_version=-1, num_samples=0, initial=True)
            await operator.close()

            async def one_round(c: FederationClient, after: int) -> int:
                m = await c.wait_for_model(after, timeout=60)
                await c.push(m.weights, base_version=m.version, num_samples=1)
                return m.version

            version = -1
            version = (await asyncio.gather(*(one_round(c, version) for c in clients)))[0]
            t0 = time.perf_counter()
            for _ in range(rounds):
                version = (await asyncio.gather(*(one_round(c, version) for c in clients)))[0]
            per_round = (time.perf_counter() - t0) / rounds
            for c in clients:
                await c.close()
        finally:
            server.stop()
    print(f"\n[3] No-compute synchronous round: {clients_n} clients, {params:,}-parameter model")
    print(
        f"    per-round overhead  {per_round * 1e3:8.1f} ms  (pull + push by every client, "
        "FedAvg, durable commit)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke run")
    parser.add_argument(
        "--only",
        choices=("fedavg", "transfer", "rounds"),
        help="run one of the three measurements",
    )
    parser.add_argument(
        "--server-config",
        metavar="TOML",
        help="transfer: start the server with --config TOML (e.g. [limits] upload_window_mb = 0)",
    )
    parser.add_argument(
        "--tmpfs",
        metavar="DIR",
        default="/dev/shm",
        help="transfer: the tmpfs for the third way (default /dev/shm; e.g. one mounted with "
        "-o huge=within_size)",
    )
    args = parser.parse_args()
    tune_malloc()  # this process is the robots: as the fedclient and fedsim.robot commands do
    run = {args.only} if args.only else {"fedavg", "transfer", "rounds"}
    q = args.quick
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}"
        f", numpy {np.__version__}; {time.strftime('%Y-%m-%d')}"
    )
    print(machine_speed())
    if "fedavg" in run:
        bench_fedavg(k=10 if q else 100, n=100_000 if q else 1_000_000, repeats=3 if q else 10)
    params = 1_000_000 if q else 10_000_000
    repeats = 2 if q else 5
    if "transfer" in run:
        ways: list[tuple[str | None, str, tuple[str, ...]]] = [
            (None, "state dir on disk, group commit (default)", ()),
            (None, "state dir on disk, --sync-updates", ("--sync-updates",)),
        ]
        if Path(args.tmpfs).is_dir():
            label = f"state dir on tmpfs (transport), {_describe(args.tmpfs)}"
            ways.append((args.tmpfs, label, ()))
        config = ("--config", args.server_config) if args.server_config else ()
        for root, label, extra in ways:
            extra = (*extra, *config)
            asyncio.run(bench_transfer(params, repeats, root, label, *extra))
            asyncio.run(bench_steady(params, 5, 2 if q else 4, root, *extra))
    if "rounds" in run:
        asyncio.run(
            bench_rounds(clients_n=10, params=100_000 if q else 1_000_000, rounds=3 if q else 10)
        )
    print(machine_speed())


def _describe(path: str) -> str:
    """``tmpfs at /dev/shm, huge=never``: whether the tmpfs keeps its files in 4 KiB pages
    decides much of an upload's time (fedserver.mounts)."""
    mount = mount_of(path)
    return mount.describe() if mount else path


if __name__ == "__main__":
    main()
