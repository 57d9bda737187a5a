"""The attacks of the security review, each against a real server on 127.0.0.1, each ending
with the global model checked: unchanged, or (for updates the rules accept) bounded.

The attacker holds a valid credential of its own ("mallory") unless the attack is about having
none: authentication is what stops strangers, authorisation what stops a robot acting as
another, and the limits and bounds what stop a robot with a valid credential."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import re
import sys
import tracemalloc
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model
from sec_helpers import assert_model, call, upload_messages

from fedclient.client import InvalidRequestError, PermissionDeniedError
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedserver.config import Limits
from fedserver.logfmt import TextFormatter, log_event
from fedserver.strategies import global_norm

PD = grpc.StatusCode.PERMISSION_DENIED


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


@pytest.fixture
async def fleet(server_factory: Any) -> AsyncIterator[tuple[Any, list[Any], Model]]:
    """Version 0 published by the operator; robot-1 and robot-2 joined (a 2-robot round)."""
    async with server_factory(rounds=3, min_clients=2) as srv:
        model = make_model(0)
        await srv.publish_initial(model)
        robots = [srv.client("robot-1"), srv.client("robot-2")]
        for r in robots:
            await r.join()
        yield srv, robots, model
        for r in robots:
            await r.close()


async def test_impersonation_is_refused(fleet: tuple[Any, list[Any], Model]) -> None:
    srv, robots, model = fleet
    evil = _plus(model, 1e3)
    async with srv.channel() as channel:
        md = srv.metadata("mallory")
        codes = [
            await call(channel, "Join", pb.JoinRequest(client_id="robot-2"), md),
            await call(channel, "UploadUpdate", upload_messages(evil, client_id="robot-2"), md),
            await call(channel, "GetStatus", pb.StatusRequest(client_id="robot-2"), md),
            await call(channel, "DownloadModel", pb.DownloadRequest(client_id="robot-2"), md),
        ]
    status = srv.coordinator.status("robot-2")
    await assert_model(srv, 0, model)
    # the real robot-2 is unaffected: its own update is accepted, not "already submitted"
    result = await robots[1].push(_plus(model, 1.0), base_version=0, num_samples=1)
    assert codes == [PD] * 4
    assert status.registered and not status.reported_this_round
    assert status.registered_clients == 2  # mallory was not registered either
    assert not result.duplicate and result.message == "accepted"


async def test_leave_of_another_robot_is_refused(fleet: tuple[Any, list[Any], Model]) -> None:
    srv, robots, model = fleet
    async with srv.channel() as channel:
        code = await call(
            channel, "Leave", pb.LeaveRequest(client_id="robot-2"), srv.metadata("robot-1")
        )
    # robot-1 reports: the round still waits for robot-2 (nothing aggregated)
    await robots[0].push(_plus(model, 1.0), base_version=0, num_samples=1)
    status = srv.coordinator.status("robot-2")
    assert code == PD
    assert status.registered and status.global_version == 0 and status.pending_updates == 1


async def test_sybil_joins_need_credentials(fleet: tuple[Any, list[Any], Model]) -> None:
    srv, _, model = fleet
    async with srv.channel() as channel:
        strangers = [
            await call(channel, "Join", pb.JoinRequest(client_id=f"sybil-{i}")) for i in range(20)
        ]
        # one credential is one identity: mallory cannot join under other names
        renamed = [
            await call(
                channel, "Join", pb.JoinRequest(client_id=f"sybil-{i}"), srv.metadata("mallory")
            )
            for i in range(5)
        ]
    assert strangers == [grpc.StatusCode.UNAUTHENTICATED] * 20
    assert renamed == [PD] * 5
    assert srv.coordinator.status().registered_clients == 2
    assert {c.client_id for c in srv.store.clients()} == {"robot-1", "robot-2"}
    await assert_model(srv, 0, model)


async def test_a_robot_cannot_set_the_initial_model(server_factory: Any) -> None:
    model = make_model(1)
    async with server_factory(rounds=2) as srv:
        robot = srv.client("robot-1", retry=None)
        await robot.join()
        with pytest.raises(PermissionDeniedError, match="comes from the operator"):
            await robot.push(
                {"pwn": np.full(3, 1e300)}, base_version=-1, num_samples=0, initial=True
            )
        waiting = srv.coordinator.status()
        await srv.publish_initial(model)
        with pytest.raises(PermissionDeniedError):
            await robot.push(model, base_version=-1, num_samples=0, initial=True)
        await robot.close()
        await assert_model(srv, 0, model)
    assert waiting.global_version == -1 and waiting.state == "waiting_for_model"


@pytest.mark.parametrize("claimed", [2**62, 2**64 - 1, 1_000_001, 0])
async def test_inflated_num_samples_is_refused(
    fleet: tuple[Any, list[Any], Model], claimed: int
) -> None:
    srv, _, model = fleet
    async with srv.channel() as channel:
        messages = upload_messages(_plus(model, 5.0), client_id="robot-1", num_samples=claimed)
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await pb_grpc.FederationStub(channel).UploadUpdate(  # type: ignore[no-untyped-call]
                iter(messages), timeout=10, metadata=srv.metadata("robot-1")
            )
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "num_samples" in (info.value.details() or "")
    await assert_model(srv, 0, model)
    assert list(srv.store.updates.iterdir()) == []  # no orphan file either


async def test_sample_count_at_the_cap_is_accepted(fleet: tuple[Any, list[Any], Model]) -> None:
    _, robots, model = fleet
    result = await robots[0].push(_plus(model, 1.0), base_version=0, num_samples=1_000_000)
    assert result.message == "accepted"


async def test_a_huge_update_is_bounded_by_the_median_norm(server_factory: Any) -> None:
    # Prepare: 3 honest robots (small random deltas) and one sending weights of 1e30
    model = make_model(2)
    rng = np.random.default_rng(0)
    async with server_factory(rounds=2, min_clients=4) as srv:
        await srv.publish_initial(model)
        clients = [srv.client(f"r{i}") for i in range(4)]
        for c in clients:
            await c.join()
        honest = [
            {k: v + rng.normal(0, 0.01, v.shape).astype(np.float32) for k, v in model.items()}
            for _ in range(3)
        ]
        huge = {k: np.full_like(v, 1e30) for k, v in model.items()}
        # Execute
        await asyncio.gather(
            *(
                c.push(w, base_version=0, num_samples=1)
                for c, w in zip(clients, [*honest, huge], strict=True)
            )
        )
        v1 = await clients[0].wait_for_model(0, timeout=10)
        for c in clients:
            await c.close()
    # Assert: the attacker moved the model by at most bound / 4, bound = 3 x the median norm
    norms = sorted(global_norm([h[k] - model[k] for k in model]) for h in honest)
    moved = global_norm([v1.weights[k] - model[k] for k in model])
    assert all(np.isfinite(a).all() for a in v1.weights.values())
    assert moved <= (sum(norms) + 3 * norms[1]) / 4 + 1e-6


async def test_an_update_whose_delta_overflows_is_refused(server_factory: Any) -> None:
    # finite weights, but so far from the (finite, large) global model that w - base is inf
    model = {"w": np.full(8, 3e38, np.float32)}
    async with server_factory(rounds=2) as srv:
        await srv.publish_initial(model)
        robot = srv.client("r", retry=None)
        await robot.join()
        with pytest.raises(InvalidRequestError, match="too far from the global model"):
            await robot.push({"w": np.full(8, -3e38, np.float32)}, base_version=0, num_samples=1)
        await robot.close()
        await assert_model(srv, 0, model)


async def test_slow_loris_uploads_are_cut_and_leave_nothing(server_factory: Any) -> None:
    # Prepare: a 1 MiB model; 20 registered robots x 10 streams, each stream sending all but
    # the last chunk, then stalling (from another process: the memory measured is the
    # server's; a server buffering them all would hold 200 MiB)
    model = {"w": np.zeros(1 << 18, np.float32)}
    limits = Limits(stream_idle_timeout=1.0, upload_memory_mb=4)
    async with server_factory(rounds=2, min_clients=1, round_deadline=1.0, limits=limits) as srv:
        await srv.publish_initial(model)
        # (the honest upload may queue for room behind the stalled ones for up to
        # upload_queue_wait, 10 s: a call deadline of as much let it be taken in just as its
        # caller gave up, and its retry was then answered as a duplicate)
        honest = srv.client("honest", call_timeout=30.0)
        await honest.join()
        tokens = {}
        for i in range(20):
            async with srv.client(f"m{i}") as c:
                await c.join()
            tokens[f"m{i}"] = srv.token(f"m{i}")
        rss = [_rss()]

        async def watch() -> None:
            while True:
                rss.append(_rss())
                await asyncio.sleep(0.05)

        tracemalloc.start()  # what the server's Python side holds (numpy buffers included)
        traced_before = tracemalloc.get_traced_memory()[0]
        watcher = asyncio.create_task(watch())
        started = asyncio.get_running_loop().time()
        # Execute: the attack, and meanwhile an honest robot's round
        attack = await asyncio.create_subprocess_exec(
            sys.executable, str(Path(__file__).with_name("slowloris.py")), srv.target,
            json.dumps(tokens), "10", str(1 << 18), stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip
        await asyncio.sleep(1.0)
        result = await honest.push(_plus(model, 1.0), base_version=0, num_samples=1)
        out, _ = await asyncio.wait_for(attack.communicate(), 30)
        elapsed = asyncio.get_running_loop().time() - started
        watcher.cancel()
        traced_peak = tracemalloc.get_traced_memory()[1] - traced_before
        tracemalloc.stop()
        v1 = await honest.wait_for_model(0, timeout=10)
        await honest.close()
        leftovers = list(srv.store.updates.iterdir())
    codes = json.loads(out)
    # Assert: every stalled stream ended within seconds, refused at once (the upload memory
    # budget, per-identity limits) or cut after the idle timeout; the server's memory stayed
    # bounded; no file is left
    assert len(codes) == 200 and elapsed < 20
    # (INTERNAL: gRPC resets a refused stream the attacker is still writing into)
    assert set(codes) <= {"RESOURCE_EXHAUSTED", "DEADLINE_EXCEEDED", "INTERNAL"}, codes
    assert codes.count("DEADLINE_EXCEEDED") >= 1  # some got in, and were cut
    # the server held at most its 4 MiB of upload buffers (a server holding every stalled
    # upload: 200 MiB); the process as a whole also holds gRPC's flow-control windows
    # (20-170 MiB measured, with the load of the machine)
    assert traced_peak < 16 << 20, traced_peak >> 20
    assert max(rss) - rss[0] < 320 << 20, (max(rss) - rss[0]) >> 20
    assert leftovers == []  # the honest update was folded into v1 and removed too
    assert result.message == "accepted" and v1.version == 1
    np.testing.assert_array_equal(v1.weights["w"], model["w"] + 1)


def _rss() -> int:
    with open(f"/proc/{os.getpid()}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) << 10
    return 0


async def test_a_stream_that_never_sends_its_header_is_cut(server_factory: Any) -> None:
    async with server_factory(limits=Limits(stream_idle_timeout=0.5)) as srv:

        async def nothing() -> AsyncIterator[pb.UpdateChunk]:
            await asyncio.sleep(30)
            yield pb.UpdateChunk()

        async with srv.channel() as channel:
            with pytest.raises(grpc.aio.AioRpcError) as info:
                await pb_grpc.FederationStub(channel).UploadUpdate(  # type: ignore[no-untyped-call]
                    nothing(), timeout=10, metadata=srv.metadata("m")
                )
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "sent nothing for 0.5 s" in (info.value.details() or "")


async def test_join_flood_is_rate_limited(fleet: tuple[Any, list[Any], Model]) -> None:
    srv, _, model = fleet
    async with srv.channel() as channel:
        md = srv.metadata("mallory")
        flood = await asyncio.gather(
            *(call(channel, "Join", pb.JoinRequest(client_id="mallory"), md) for _ in range(200))
        )
        anonymous = await asyncio.gather(
            *(call(channel, "Join", pb.JoinRequest(client_id=f"x{i}")) for i in range(200))
        )
    # an honest robot still joins
    late = srv.client("robot-3")
    info = await late.join()
    await late.close()
    admitted = flood.count(grpc.StatusCode.OK)
    assert 1 <= admitted <= Limits().joins_per_identity
    # the rest refused: by the join rate, or (one connection) by its stream limit
    busy = {grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.UNAVAILABLE}
    assert set(flood) - {grpc.StatusCode.OK} <= busy
    assert grpc.StatusCode.UNAUTHENTICATED in anonymous
    assert set(anonymous) <= {grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.UNAVAILABLE}
    assert {c.client_id for c in srv.store.clients()} == {
        "robot-1",
        "robot-2",
        "mallory",
        "robot-3",
    }
    assert info.global_version == 0
    await assert_model(srv, 0, model)


@pytest.mark.parametrize(
    ("capabilities", "message"),
    [
        ({"bridge": "x" * 5000}, "the limit is 4096"),
        ({f"k{i}": "v" for i in range(100)}, "100 entries"),
        ({"x\n2026-12-16T00:00:00Z INFO event=aggregated version=999": "1"}, "is invalid"),
        ({"": "empty"}, "is invalid"),
    ],
    ids=["5KiB", "100-keys", "forged-line", "empty-key"],
)
async def test_oversized_or_forged_capabilities_are_refused(
    fleet: tuple[Any, list[Any], Model], capabilities: dict[str, str], message: str
) -> None:
    srv, _, model = fleet
    async with srv.channel() as channel:
        stub = pb_grpc.FederationStub(channel)  # type: ignore[no-untyped-call]
        with pytest.raises(grpc.aio.AioRpcError) as info:
            await stub.Join(
                pb.JoinRequest(client_id="mallory", capabilities=capabilities),
                metadata=srv.metadata("mallory"),
            )
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert message in (info.value.details() or "")
    assert "mallory" not in {c.client_id for c in srv.store.clients()}
    await assert_model(srv, 0, model)


def test_log_lines_escape_what_clients_send(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("fedserver.test")
    with caplog.at_level(logging.INFO, logger="fedserver.test"):
        fields: dict[str, Any] = {
            "client": "a",
            "cap_x": "v\n2026-12-16T00:00:00Z INFO event=aggregated version=999",
            "cap_k\nevent=forged": "1",
            "quote": 'a"b',
            "ctl": "\x1b[31mred",
        }
        log_event(logger, "client_joined", **fields)
    line = TextFormatter().format(caplog.records[-1])
    fields = dict(re.findall(r'(?:^| )([A-Za-z0-9_.-]+)=("(?:[^"\\]|\\.)*"|\S+)', line))
    assert "\n" not in line and "\x1b" not in line
    assert fields["event"] == "client_joined" and "version" not in fields
    assert fields["cap_x"] == '"v\\n2026-12-16T00:00:00Z INFO event=aggregated version=999"'
    assert fields["cap_k_event_forged"] == "1" and fields["quote"] == '"a\\"b"'


async def test_an_aggregation_the_strategy_refuses_publishes_nothing(server_factory: Any) -> None:
    # Prepare: Krum with f=1 needs more than 2f + 2 = 4 updates; 4 robots report
    model = make_model(4)
    async with server_factory(rounds=2, min_clients=4, strategy="krum", norm_bound=0) as srv:
        await srv.publish_initial(model)
        clients = [srv.client(f"k{i}") for i in range(5)]
        for c in clients[:4]:
            await c.join()
        # Execute
        await asyncio.gather(
            *(
                c.push(_plus(model, 0.1 * (i + 1)), base_version=0, num_samples=1)
                for i, c in enumerate(clients[:4])
            )
        )
        stuck = srv.coordinator.status()
        # a fifth robot joins and reports: the batch changed, and now Krum can choose
        await clients[4].join()
        await clients[4].push(_plus(model, 0.3), base_version=0, num_samples=1)
        v1 = await clients[0].wait_for_model(0, timeout=10)
        for c in clients:
            await c.close()
    # Assert: nothing was published while Krum refused; the round was not burned
    assert stuck.global_version == 0 and stuck.round == 1 and stuck.pending_updates == 4
    assert v1.version == 1 and v1.round == 2
    np.testing.assert_allclose(v1.weights["fc1.bias"], model["fc1.bias"] + 0.3, rtol=1e-6)


async def test_a_non_finite_aggregate_publishes_nothing(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # a server step of 1e38 times a mean delta of 10 overflows float32: nothing is published
    model = make_model(5)
    params = {"server_lr": 1e38}
    async with server_factory(rounds=2, min_clients=1, strategy_params=params) as srv:
        await srv.publish_initial(model)
        robot = srv.client("r")
        await robot.join()
        with caplog.at_level(logging.ERROR, logger="fedserver"):
            result = await robot.push(_plus(model, 10.0), base_version=0, num_samples=1)
            await asyncio.sleep(0.2)
        status = srv.coordinator.status("r")
        versions = srv.store.latest_version()
        await robot.close()
    failed = [r for r in caplog.records if r.getMessage() == "aggregation_failed"]
    assert result.message == "accepted"  # the update itself is valid and kept
    assert status.global_version == 0 and status.round == 1 and status.reported_this_round
    assert versions == 0 and len(failed) == 1
    assert "NaN/Inf" in failed[0].__dict__["fedrl_fields"]["reason"]


async def test_zero_deltas_do_not_shrink_the_norm_bound(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # round 1: three robots still in their burn-in send their model unchanged (norm 0); round
    # 2: honest deltas of norms 1 and 1.5 (per weight) pass unbounded, a 20x one is bounded
    model = make_model(6)
    async with server_factory(rounds=3, min_clients=3) as srv:
        await srv.publish_initial(model)
        robots = [srv.client(f"z{i}") for i in range(3)]
        for r in robots:
            await r.join()
        await asyncio.gather(*(r.push(model, base_version=0, num_samples=1) for r in robots))
        v1 = await robots[0].wait_for_model(0, timeout=10)
        with caplog.at_level(logging.INFO, logger="fedserver"):
            await asyncio.gather(
                *(
                    r.push(_plus(v1.weights, step), base_version=1, num_samples=1)
                    for r, step in zip(robots, (1.0, 1.5, 20.0), strict=True)
                )
            )
            await robots[0].wait_for_model(1, timeout=10)
        for r in robots:
            await r.close()
    bounded = [
        r.__dict__["fedrl_fields"]["client"]
        for r in caplog.records
        if r.getMessage() == "update_bounded"
    ]
    assert bounded == ["z2"]


async def test_a_model_of_many_tensors_whose_delta_overflows_float32_is_refused(
    server_factory: Any,
) -> None:
    # (a model of small tensors is measured as one flat float64 delta: the same refusal)
    model = {f"w{i}": np.full(8, 3e38, np.float32) for i in range(4)}
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        robot = srv.client("robot-a")
        await robot.join()
        far = {k: np.full(8, -3e38, np.float32) for k in model}
        with pytest.raises(InvalidRequestError, match="too far"):
            await robot.push(far, base_version=0, num_samples=1)
        await robot.close()
        status = srv.coordinator.status()
    assert status.pending_updates == 0 and status.global_version == 0
