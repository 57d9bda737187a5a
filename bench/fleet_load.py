"""Fleet load generator: N light robots in a few processes against one fedserver, for a
bounded number of synchronous rounds, on loopback. Prints round times, the server's peak
memory and whether anything was lost (it asserts nothing; the exit code is 1 if an update
acknowledged to a robot is not in the final versions).

A light robot is a real ``FederationClient`` (its own connection and credential) that does
what a fedclient robot does on the wire, with the training replaced by a sleep: join, long-poll
the next version, "train", upload (an idempotent update id) and long-poll the next version in
the same call (``ExchangeSmall`` for a model of up to 1 MiB, else ``Exchange``; ``--stream``:
``Exchange`` whatever the size; ``--separate``: two calls, as before), repeat, leave. The
model has the paper's Q-network shape unless ``--params`` asks for a flat one of that size.

    python bench/fleet_load.py --robots 200 --processes 4 --rounds 5
    python bench/fleet_load.py --robots 1000 --train 0 --rounds 6     # federation overhead only
    python bench/fleet_load.py --robots 200 --auth none        # the same without tokens
    python bench/fleet_load.py --robots 1000 --train 0 --rounds 6 --kill-in-round 3
    python bench/fleet_load.py --auth-cost                     # per-call cost of auth

``--kill-in-round K`` SIGKILLs the server once half the robots' updates of round K are
accepted, restarts it on the same port and state dir, and reports how long round K took
and whether an update acknowledged before the crash was lost (the group commit's promise at
fleet scale: the update files are written, not synced, when acknowledged).

``--auth-cost`` measures what authentication adds to one call: sequential GetStatus calls
of one client, and the same from 50 concurrent clients, against servers with ``--auth
none``, tokens, and mTLS.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from benchlib import (
    OPERATOR,
    ServerProcess,
    cpu_share,
    cpu_ticks,
    flat_model,
    machine_speed,
    mlp_model,
    provision_tokens,
    token_credentials,
)

from fedclient.client import ClientCredentials, FederationClient, GlobalModel, RetryPolicy
from fedrl.memory import tune_malloc
from fedrl.wire import SMALL_EXCHANGE_BYTES
from fedserver.store import StateStore

HERE = Path(__file__).resolve().parent


# -- one worker process: a slice of the fleet -------------------------------------------------
async def _robot(
    cid: str,
    target: str,
    creds: ClientCredentials | None,
    train: float,
    seed: int,
    exchange: bool,
    small: bool,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    client = FederationClient(
        target,
        cid,
        credentials=creds,
        retry=RetryPolicy(initial=0.2, max_delay=2.0, max_elapsed=300),
        call_timeout=120,
        small_exchange_bytes=SMALL_EXCHANGE_BYTES if small else 0,
    )
    acked, acked_at, uploads, downloads = [], [], [], []
    async with client:
        await client.join()
        held = -1
        prefetched: GlobalModel | None = None
        while True:
            t0 = time.perf_counter()
            if prefetched is not None and prefetched.version > held:
                model, prefetched = prefetched, None
            else:
                model = await client.wait_for_model(held, timeout=1800, poll=20)
            downloads.append(time.perf_counter() - t0)
            if model.run_complete:
                await client.leave("done")
                break
            if train:
                await asyncio.sleep(train * rng.uniform(0.8, 1.2))
            # "trained" in place (one model per robot in memory): one weight moved, as what
            # the federation does with an update costs the same whatever its values
            trained = model.weights
            moved = next(iter(trained.values())).reshape(-1)
            moved[0] = moved[0] + rng.normal(0, 1e-3)
            uid = f"{cid}-v{model.version}"
            t0 = time.perf_counter()
            if exchange:  # the upload and the long-poll for the next version in one call
                _, following = await client.push_and_pull(
                    trained, base_version=model.version, num_samples=100, update_id=uid, wait=20
                )
                prefetched = following if isinstance(following, GlobalModel) else None
            else:
                await client.push(
                    trained, base_version=model.version, num_samples=100, update_id=uid
                )
            uploads.append(time.perf_counter() - t0)
            acked.append(uid)
            acked_at.append(time.time())
            held = model.version
    return {
        "acked": acked,
        "acked_at": acked_at,
        "uploads": uploads,
        "downloads": downloads,
        "final": model.version,
    }


async def _worker(spec: dict[str, Any]) -> list[dict[str, Any]]:
    tokens: dict[str, str | None] = spec["tokens"]
    return await asyncio.gather(
        *(
            _robot(
                cid,
                spec["target"],
                token_credentials(tok),
                spec["train"],
                i,
                spec["mode"] != "separate",
                spec["mode"] == "small",
            )
            for i, (cid, tok) in enumerate(tokens.items())
        )
    )


# -- the fleet ---------------------------------------------------------------------------------
def _start_workers(
    target: str,
    tokens: dict[str, str | None],
    processes: int,
    train: float,
    workdir: Path,
    mode: str,
) -> list[subprocess.Popen[bytes]]:
    ids = sorted(tokens)
    procs = []
    for p in range(processes):
        share = {cid: tokens[cid] for cid in ids[p::processes]}
        spec = workdir / f"worker{p}.json"
        spec.write_text(
            json.dumps({"target": target, "tokens": share, "train": train, "mode": mode})
        )
        procs.append(
            subprocess.Popen(
                [sys.executable, str(HERE / "fleet_load.py"), "--worker", str(spec)],
                env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
            )
        )
    return procs


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class Crash:
    """When the server was killed, and after how much of the round."""

    workers_started: float
    killed: float = 0.0
    accepted: int = 0
    serving: float = 0.0


def _crash(
    server: ServerProcess, workers: list[subprocess.Popen[bytes]], round_no: int, robots: int
) -> Crash:
    """SIGKILL ``server`` once half the robots' updates of round ``round_no`` are accepted
    (from its log); return when it is dead."""
    crash = Crash(workers_started=time.time())
    wanted = max(1, robots // 2)
    deadline = time.monotonic() + 3600
    offset, tag = 0, b'"update_accepted"'

    def newly_accepted() -> int:
        """Round ``round_no``'s acceptances in the log's complete lines not read yet."""
        nonlocal offset
        with open(server.log, "rb") as log:  # (only the new lines: little CPU taken)
            log.seek(offset)
            lines = log.read().split(b"\n")[:-1]
        offset += sum(len(line) + 1 for line in lines)
        return sum(
            1
            for line in lines
            if line.startswith(b"{") and tag in line and json.loads(line).get("round") == round_no
        )

    while time.monotonic() < deadline:
        crash.accepted += newly_accepted()
        if crash.accepted >= wanted:
            break
        if server.proc.poll() is not None or any(w.poll() is not None for w in workers):
            raise SystemExit(f"the run ended before round {round_no} was half done")
        time.sleep(0.05)
    else:
        raise SystemExit(f"round {round_no} was not half done in an hour")
    server.proc.kill()
    crash.killed = time.time()
    server.proc.wait(timeout=60)
    crash.accepted += newly_accepted()  # (those logged before it died)
    return crash


def _lost(state_dir: Path, acked: set[str], rounds: int, robots: int) -> tuple[int, bool]:
    """(acknowledged updates not folded into a version, every version has every robot)."""
    store = StateStore(state_dir)
    try:
        rows = store._db.execute("SELECT update_id, applied_version FROM updates").fetchall()
    finally:
        store.close()
    applied = {uid: v for uid, v in rows}
    missing = sum(1 for uid in acked if not (applied.get(uid) or 0) >= 1)
    per_version: dict[int, int] = {}
    for uid, v in rows:
        if uid in acked:
            per_version[v] = per_version.get(v, 0) + 1
    complete = all(per_version.get(v, 0) == robots for v in range(1, rounds + 1))
    return missing, complete


_MODES = {
    "small": "ExchangeSmall (Exchange past 1 MiB)",
    "stream": "Exchange",
    "separate": "upload and download apart",
}


def _mode(args: argparse.Namespace) -> str:
    return "separate" if args.separate else "stream" if args.stream else "small"


def run_fleet(args: argparse.Namespace) -> int:
    if args.kill_in_round is not None and not 1 <= args.kill_in_round <= args.rounds:
        raise SystemExit(f"--kill-in-round must be a round of the run (1..{args.rounds})")
    ids = [f"robot-{i:04d}" for i in range(args.robots)]
    speed_before = machine_speed()
    ticks_before = cpu_ticks()
    with tempfile.TemporaryDirectory(dir=args.state_root) as tmp:
        workdir = Path(tmp)
        state = workdir / "state"
        model = flat_model(args.params) if args.params else mlp_model()
        init = workdir / "init.npz"
        np.savez(init, **model)  # type: ignore[arg-type]
        tokens: dict[str, str | None]
        if args.auth == "none":
            tokens = dict.fromkeys(ids)
        else:
            tokens = dict(provision_tokens(state, ids))
            tokens.pop(OPERATOR)
        extra = ["--sync-updates"] if args.sync_updates else []
        if args.server_config:
            extra += ["--config", str(Path(args.server_config).resolve())]
        if args.auth == "none":
            extra += ["--auth", "none"]
        if args.kill_in_round:  # (the restarted server must be where the robots call)
            extra += ["--listen", f"127.0.0.1:{_free_port()}"]
        server_args = [
            "--rounds", str(args.rounds), "--min-clients", str(args.robots),
            "--round-deadline", "3600", "--initial-model", str(init), "--exit-when-done",
            *extra,
        ]  # fmt: skip
        server = ServerProcess(workdir, *server_args, state_dir=state)
        started = time.perf_counter()
        workers = _start_workers(
            server.target, tokens, args.processes, args.train, workdir, _mode(args)
        )
        servers = [server]
        crash: Crash | None = None
        if args.kill_in_round:
            crash = _crash(server, workers, args.kill_in_round, args.robots)
            (workdir / "restarted").mkdir()
            server = ServerProcess(workdir / "restarted", *server_args, state_dir=state)
            crash.serving = time.time()
            servers.append(server)
        results: list[dict[str, Any]] = []
        for w in workers:
            if w.wait(timeout=3600) != 0:
                raise SystemExit(f"a robot process failed (exit {w.returncode}); see above")
        for p in range(args.processes):  # (a file: a library's stray print cannot corrupt it)
            results += json.loads((workdir / f"worker{p}.out.json").read_text())
        wall = time.perf_counter() - started
        ticks_after = cpu_ticks()
        server.wait(timeout=120)
        aggregated = [e for s in servers for e in s.events("aggregated")]
        refused = Counter(
            e.get("error", "?") for s in servers for e in s.events("request_rejected")
        )
        acked = {uid for r in results for uid in r["acked"]}
        missing, complete = _lost(state, acked, args.rounds, args.robots)
    stamps = [e["ts"] for e in aggregated]
    rounds = [b - a for a, b in itertools.pairwise(stamps)]
    killed_round = None
    if crash is not None and len(stamps) >= args.kill_in_round:  # (its version's stamp)
        k = args.kill_in_round - 1
        killed_round = (stamps[k - 1] if k else crash.workers_started, stamps[k])
        if k:
            del rounds[k - 1]  # (not one of the rounds the figures below are of)
    peak_rss = max(s.peak_rss for s in servers)
    peak_anon = max(s.peak_anon for s in servers)
    cpu_seconds = sum(s.cpu_seconds for s in servers)
    uploads = [u for r in results for u in r["uploads"]]
    nbytes = sum(a.nbytes for a in model.values())
    moved = 2 * nbytes * args.robots  # every robot downloads and uploads the model once
    print(
        f"fleet: {args.robots} robots in {args.processes} processes, {args.rounds} rounds, "
        f"model {sum(a.size for a in model.values()):,} params ({nbytes / 1e3:.0f} kB), "
        f"train {args.train:g} s, auth {args.auth}, "
        f"{'fsync per update' if args.sync_updates else 'group commit'}, "
        f"{_MODES[_mode(args)]}"
    )
    print(f"  before: {speed_before}\n  after:  {machine_speed()}")
    print(
        f"  wall time            {wall:8.1f} s  (the machine's CPU time meanwhile: "
        f"{cpu_share(ticks_before, ticks_after)})"
    )
    if rounds:
        p50, p99 = np.percentile(rounds, 50), np.percentile(rounds, 99)
        print(
            f"  round time           p50 {p50:6.2f} s  p99 {p99:.2f} s  (min {min(rounds):.2f}; "
            f"rounds 2..{args.rounds}, train {args.train:g} s of it)"
        )
        print(
            f"  bytes moved          {moved / 1e6:8.1f} MB per round = "
            f"{moved / 1e6 / (p50 - args.train):.0f} MB/s over the round's non-training time"
        )
    print(
        f"  upload latency       median {statistics.median(uploads) * 1e3:6.0f} ms  "
        f"p95 {np.percentile(uploads, 95) * 1e3:.0f} ms"
    )
    print(
        f"  server peak RSS      {peak_rss / 2**20:8.0f} MiB  (anonymous, sampled every "
        f"0.2 s: {peak_anon / 2**20:.0f} MiB; the rest is mapped files)"
    )
    shown = ", ".join(f"{n} {name}" for name, n in refused.most_common()) or "none"
    print(f"  calls refused        {shown} (the robots retried them)")
    per_round = sum(s.cpu_between(stamps[1], stamps[-1]) for s in servers) / max(1, len(stamps) - 2)
    robots_cpu = sum(r.get("process_cpu", 0.0) for r in results)
    print(
        f"  server CPU           {per_round:8.2f} s per round (rounds 2..{args.rounds}); "
        f"{cpu_seconds:.1f} s in all, joins included"
    )
    print(
        f"  robots' CPU          {robots_cpu / args.rounds:8.2f} s per round on average "
        f"(all {args.processes} processes; joins included, imports not)"
    )
    if crash is not None:
        base = f"-v{args.kill_in_round - 1}"  # (round K's updates are built on version K-1)
        before = sum(
            1
            for r in results
            for uid, at in zip(r["acked"], r["acked_at"], strict=True)
            if uid.endswith(base) and at < crash.killed
        )
        print(
            f"  SIGKILL in round {args.kill_in_round}  after {crash.accepted} of its updates were "
            f"accepted ({before} of them acknowledged); serving again "
            f"{crash.serving - crash.killed:.2f} s later"
        )
        if killed_round is not None:
            start, end = killed_round
            print(
                f"  round {args.kill_in_round}'s version    "
                f"{end - crash.killed:8.2f} s after the kill (the round took {end - start:.2f} s "
                "in all; not in the round times above)"
            )
    print(
        f"  versions published   {len(aggregated)} of {args.rounds}; acknowledged updates "
        f"{len(acked)}; lost {missing}; every version has all {args.robots}: {complete}"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {"rounds": rounds, "uploads": uploads, "peak_rss": peak_rss,
                 "peak_anon": peak_anon,
                 "cpu": cpu_seconds, "cpu_per_round": per_round, "wall": wall,
                 "lost": missing,
                 "complete": complete, "bytes_per_round": moved}
            )
        )  # fmt: skip
    return 0 if missing == 0 and complete and len(aggregated) == args.rounds else 1


# -- authentication cost ---------------------------------------------------------------------
async def _calls(
    target: str, creds: list[ClientCredentials | None], calls: int
) -> tuple[float, float]:
    """(seconds per GetStatus call, each client making ``calls`` calls back to back; seconds
    per client of connecting, handshake included, all clients at once)."""
    clients = [
        FederationClient(target, f"robot-{i:04d}", credentials=c) for i, c in enumerate(creds)
    ]
    try:
        t0 = time.perf_counter()
        await asyncio.gather(*(c.status() for c in clients))  # connect (and handshake)
        connect = (time.perf_counter() - t0) / len(clients)
        t0 = time.perf_counter()

        async def loop(c: FederationClient) -> None:
            for _ in range(calls):
                await c.status()

        await asyncio.gather(*(loop(c) for c in clients))
        return (time.perf_counter() - t0) / (calls * len(clients)), connect
    finally:
        for c in clients:
            await c.close()


def _identify_cost(n: int = 100_000) -> None:
    """The server's own work per call: identify the caller and authorise the call."""
    from fedserver.auth import Authenticator, CredentialDB, Identity, authorize
    from fedserver.certs import init_ca, issue_robot, parse_peer_certificate

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        tokens = list(provision_tokens(root / "state", [f"r{i}" for i in range(1000)]).values())
        init_ca(root / "certs", ["127.0.0.1"])
        pems = [issue_robot(root / "certs", f"r{i}").cert.read_bytes() for i in range(100)]
        by_token = Authenticator("token", CredentialDB(root / "state"))
        by_cert = Authenticator(
            "mtls", CredentialDB(root / "state"), parse_certificate=parse_peer_certificate
        )
        for pem in pems:
            by_cert.identify(None, pem)
        calls: list[tuple[str, Callable[[int], Identity]]] = [
            ("token (SHA-256, 1,000 robots)", lambda i: by_token.identify(tokens[i % 1000], None)),
            ("mTLS (certificate seen before)", lambda i: by_cert.identify(None, pems[i % 100])),
        ]
        for label, call in calls:
            t0 = time.perf_counter()
            for i in range(n):
                authorize(call(i), "status", "")
            print(f"  server work per call, {label}: {(time.perf_counter() - t0) / n * 1e6:.1f} us")
        t0 = time.perf_counter()
        for pem in pems * 10:
            parse_peer_certificate(pem)
        print(
            f"  first call of a connection, mTLS: +{(time.perf_counter() - t0) / 1e3 * 1e6:.0f} us"
        )
        by_token.close()
        by_cert.close()


def run_auth_cost(args: argparse.Namespace) -> int:
    from fedserver.certs import init_ca, issue_robot

    _identify_cost()
    print(f"auth cost: GetStatus round trips, {args.calls} per client (median of {args.repeats})")
    for mode in ("none", "token", "mtls"):
        for concurrent in (1, 50):
            samples, connects = [], []
            for _ in range(args.repeats):
                with tempfile.TemporaryDirectory() as tmp:
                    workdir = Path(tmp)
                    ids = [f"robot-{i:04d}" for i in range(concurrent)]
                    extra: list[str] = []
                    creds: list[ClientCredentials | None] = [None] * concurrent
                    if mode == "token":
                        tokens = provision_tokens(workdir / "state", ids)
                        creds = [ClientCredentials(token=tokens[i]) for i in ids]
                    elif mode == "mtls":
                        init_ca(workdir / "certs", ["127.0.0.1"])
                        ca = (workdir / "certs" / "ca.pem").read_bytes()
                        creds = []
                        for cid in ids:
                            paths = issue_robot(workdir / "certs", cid)
                            creds.append(
                                ClientCredentials(
                                    tls_ca=ca,
                                    tls_cert=paths.cert.read_bytes(),
                                    tls_key=paths.key.read_bytes(),
                                )
                            )
                        extra = [
                            "--tls-cert", str(workdir / "certs" / "server.pem"),
                            "--tls-key", str(workdir / "certs" / "server.key"),
                            "--client-ca", str(workdir / "certs" / "ca.pem"),
                        ]  # fmt: skip
                    else:
                        extra = ["--auth", "none"]
                    server = ServerProcess(workdir, *extra)
                    try:
                        per_call, connect = asyncio.run(
                            _calls(server.target, creds, args.calls // concurrent or 1)
                        )
                    finally:
                        server.stop()
                    samples.append(per_call)
                    connects.append(connect)
            median = statistics.median(samples)
            print(
                f"  {mode:5s} {concurrent:3d} client(s): {median * 1e6:7.0f} us per call, "
                f"{1 / median:7.0f} calls/s; connecting {statistics.median(connects) * 1e3:.1f}"
                " ms per client"
            )
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=200)
    p.add_argument("--processes", type=int, default=4, help="worker processes for the robots")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--train", type=float, default=1.0, help="seconds a robot 'trains' per round")
    p.add_argument("--params", type=int, default=0, help="a flat model of this many floats")
    p.add_argument("--auth", choices=["token", "none"], default="token")
    p.add_argument("--sync-updates", action="store_true", help="fsync each update (not grouped)")
    p.add_argument("--state-root", help="put the state dir under this directory (e.g. /dev/shm)")
    p.add_argument(
        "--server-config",
        metavar="TOML",
        help="start the server with --config TOML (e.g. [limits] upload_window_mb = 0)",
    )
    p.add_argument("--json", help="also write the raw figures here")
    p.add_argument(
        "--kill-in-round",
        type=int,
        metavar="K",
        help="SIGKILL the server when half of round K's updates are in, and restart it",
    )
    p.add_argument(
        "--separate",
        action="store_true",
        help="upload and long-poll in two calls per round (as before Exchange) instead of one",
    )
    p.add_argument(
        "--stream",
        action="store_true",
        help="stream every update (Exchange), also those ExchangeSmall would carry",
    )
    p.add_argument("--auth-cost", action="store_true", help="measure the per-call auth cost")
    p.add_argument("--calls", type=int, default=2000, help="--auth-cost: calls per measurement")
    p.add_argument("--repeats", type=int, default=3, help="--auth-cost: measurements per mode")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        tune_malloc()  # (a robots' process: as the fedclient and fedsim.robot commands do)
        spec = json.loads(Path(args.worker).read_text())
        before = resource.getrusage(resource.RUSAGE_SELF)  # (after the imports)
        results = asyncio.run(_worker(spec))
        after = resource.getrusage(resource.RUSAGE_SELF)
        results[0]["process_cpu"] = (
            after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
        )
        Path(args.worker).with_suffix(".out.json").write_text(json.dumps(results))
        return 0
    if args.auth_cost:
        return run_auth_cost(args)
    return run_fleet(args)


if __name__ == "__main__":
    sys.exit(main())
