"""The floor gRPC Python sets under a synchronous round: ``fleet_load.py``'s message
pattern with none of the federation's work.

N robots (one connection each, in P processes) each make one bidirectional call per round,
as ``Exchange`` does: a 200-byte header and the model's bytes up, then a 20-byte
acknowledgement, a 200-byte header and the model's bytes down once all N robots have
uploaded. The server only counts the uploads: no authentication, checksums, files, SQLite,
aggregation or logging. What a round costs here is what any server written on gRPC Python
pays on this machine before doing anything; compare with ``fleet_load.py --train 0``.
``--unary``: one unary call per robot per round instead, as ``ExchangeSmall`` makes (the
header and the model up in one message; the acknowledgement, a header and the model down in
another).

    python bench/grpc_floor.py --robots 1000 --processes 4 --rounds 8 [--unary]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import grpc

METHOD = "/floor.Floor/Exchange"
UNARY_METHOD = "/floor.Floor/Unary"
HEADER = b"h" * 200
ACK = b"a" * 20
OPTIONS = [
    ("grpc.max_receive_message_length", 16 << 20),
    ("grpc.max_send_message_length", 16 << 20),
]


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def _serve(robots: int, rounds: int, model_bytes: int, port_file: Path) -> None:
    model = os.urandom(model_bytes)
    gates: dict[int, asyncio.Event] = {}  # round -> set when its last upload arrived
    state = {"uploads": 0, "round": 0}
    closes: list[tuple[float, float]] = []  # (wall clock, server CPU) at each round's close
    done = asyncio.Event()

    def counted() -> asyncio.Event:
        """Count one upload (closing the round with the last); the gate of its round."""
        gate = gates.setdefault(state["round"], asyncio.Event())
        state["uploads"] += 1
        if state["uploads"] == robots:
            closes.append((time.perf_counter(), _cpu()))
            state["uploads"] = 0
            state["round"] += 1
            gate.set()
            if state["round"] == rounds:
                done.set()
        return gate

    async def exchange(requests: AsyncIterator[bytes], context: Any) -> AsyncIterator[bytes]:
        async for _ in requests:
            pass
        yield ACK
        await counted().wait()
        yield HEADER
        yield model

    async def unary(request: bytes, context: Any) -> bytes:
        await counted().wait()
        return ACK + HEADER + model

    server = grpc.aio.server(options=OPTIONS)
    handlers = {
        "Exchange": grpc.stream_stream_rpc_method_handler(exchange),
        "Unary": grpc.unary_unary_rpc_method_handler(unary),
    }
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler("floor.Floor", handlers),)
    )
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    port_file.write_text(str(port))
    await done.wait()
    await asyncio.sleep(0.5)  # the last round's downloads
    await server.stop(1)
    print(json.dumps(closes))


async def _robot(
    target: str, rounds: int, model_bytes: int, unary: bool, timeout: float | None
) -> None:
    model = b"m" * model_bytes
    channel = grpc.aio.insecure_channel(
        target, options=[*OPTIONS, ("grpc.use_local_subchannel_pool", 1)]
    )
    call_of = channel.stream_stream(METHOD)
    unary_of = channel.unary_unary(UNARY_METHOD)
    async with channel:
        for _ in range(rounds):
            if unary:
                answer = await unary_of(
                    HEADER + model, metadata=(("authorization", "x"),), timeout=timeout
                )
                if len(answer) != len(ACK) + len(HEADER) + model_bytes:
                    raise RuntimeError(f"unexpected answer of {len(answer)} bytes")
                continue

            async def messages() -> AsyncIterator[bytes]:
                yield HEADER
                yield model

            call = call_of(messages(), metadata=(("authorization", "x"),), timeout=timeout)
            got = [m async for m in call]
            if len(got) != 3 or len(got[2]) != model_bytes:
                raise RuntimeError(f"unexpected answer: {[len(m) for m in got]}")


async def _worker(args: argparse.Namespace) -> None:
    timeout = args.timeout or None
    await asyncio.gather(
        *(
            _robot(args.target, args.rounds, args.bytes, args.unary, timeout)
            for _ in range(args.robots)
        )
    )
    print(_cpu())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=1000)
    p.add_argument("--processes", type=int, default=4)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--bytes", type=int, default=132_748, help="model size (the paper's MLP)")
    p.add_argument("--unary", action="store_true", help="one unary call per round (ExchangeSmall)")
    p.add_argument(
        "--timeout", type=float, default=0, help="a deadline on each call, seconds (0: none)"
    )
    p.add_argument("--role", choices=["server", "worker"], help=argparse.SUPPRESS)
    p.add_argument("--target", help=argparse.SUPPRESS)
    p.add_argument("--port-file", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "server":
        asyncio.run(_serve(args.robots, args.rounds, args.bytes, Path(args.port_file)))
        return 0
    if args.role == "worker":
        asyncio.run(_worker(args))
        return 0
    me = [sys.executable, str(Path(__file__).resolve())]
    with tempfile.TemporaryDirectory() as tmp:
        port_file = Path(tmp) / "port"
        server = subprocess.Popen(
            [*me, "--role", "server", "--robots", str(args.robots), "--rounds", str(args.rounds),
             "--bytes", str(args.bytes), "--port-file", str(port_file)],
            stdout=subprocess.PIPE,
        )  # fmt: skip
        for _ in range(300):
            if port_file.exists() and port_file.read_text():
                break
            time.sleep(0.05)
        else:
            server.kill()
            raise SystemExit("the server did not start")
        target = f"127.0.0.1:{port_file.read_text()}"
        shares = [args.robots // args.processes + (i < args.robots % args.processes)
                  for i in range(args.processes)]  # fmt: skip
        workers = [
            subprocess.Popen(
                [
                    *me,
                    "--role",
                    "worker",
                    "--target",
                    target,
                    "--robots",
                    str(n),
                    "--rounds",
                    str(args.rounds),
                    "--bytes",
                    str(args.bytes),
                    "--timeout",
                    str(args.timeout),
                    *(["--unary"] if args.unary else []),
                ],
                stdout=subprocess.PIPE,
            )
            for n in shares
        ]
        robots_cpu = 0.0
        for w in workers:
            out, _ = w.communicate(timeout=1800)
            if w.returncode != 0:
                server.kill()
                raise SystemExit("a robot process failed")
            robots_cpu += float(out)
        out, _ = server.communicate(timeout=60)
    closes = json.loads(out)
    rounds = [b[0] - a[0] for a, b in itertools.pairwise(closes)]
    cpu = [b[1] - a[1] for a, b in itertools.pairwise(closes)]
    print(
        f"grpc floor: {args.robots} robots in {args.processes} processes, {args.rounds} rounds, "
        f"{args.bytes / 1e3:.0f} kB up and down per robot per round, "
        f"{'one unary call' if args.unary else 'one bidirectional call'} each, "
        f"{f'deadline {args.timeout:g} s' if args.timeout else 'no deadline'}"
    )
    print(f"  round time           p50 {statistics.median(rounds):6.2f} s  (rounds 2..)")
    print(f"  server CPU           {statistics.median(cpu):6.2f} s per round")
    print(f"  robots' CPU          {robots_cpu / args.rounds:6.2f} s per round (all processes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
