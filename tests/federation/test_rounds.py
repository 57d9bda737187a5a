"""Synchronous FedAvg over real gRPC on 127.0.0.1: rounds, versions, deadlines, missed rounds."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fedclient.client import FederationClient, StaleUpdateError

pytestmark = pytest.mark.asyncio


def _shifted(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


async def _train_round(
    client: FederationClient, after: int, amount: float, samples: int = 100
) -> tuple[int, Model]:
    """Pull the next global model, 'train' (shift every weight), push; return base + weights."""
    model = await client.wait_for_model(after, timeout=20)
    trained = _shifted(model.weights, amount)
    await client.push(trained, base_version=model.version, num_samples=samples)
    return model.version, model.weights


async def test_three_clients_run_four_rounds_of_uniform_fedavg(server_factory: Any) -> None:
    # Prepare
    initial = make_model(0)
    async with server_factory(rounds=4, min_clients=3) as srv:
        clients = [srv.client(f"robot-{i}") for i in range(3)]
        for c in clients:
            await c.join()
        await srv.publish_initial(initial)
        offsets = [1.0, 2.0, 6.0]  # uniform mean = 3.0 per round
        # Execute
        version = -1
        for _ in range(4):
            results = await asyncio.gather(
                *(_train_round(c, version, off) for c, off in zip(clients, offsets, strict=True))
            )
            version = results[0][0]
            assert {r[0] for r in results} == {version}  # everyone trained on the same base
        final = await clients[1].wait_for_model(version, timeout=20)
        status = await clients[2].status()
        # Assert
        assert final.version == 4 and final.run_complete
        for name, w in initial.items():
            np.testing.assert_allclose(final.weights[name], w + 12.0, rtol=1e-5, atol=1e-5)
        assert status.state == "complete" and status.missed_rounds == []
        for c in clients:
            await c.leave("done")
            await c.close()


async def test_weighted_fedavg_uses_sample_counts(server_factory: Any) -> None:
    initial = make_model(1)
    # norm_bound off: b's delta is 5x a's on purpose (the bound would shorten it to 3x)
    async with server_factory(
        rounds=1, min_clients=2, strategy_params={"weighted": True}, norm_bound=0
    ) as srv:
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        await srv.publish_initial(initial)
        await asyncio.gather(
            _train_round(a, -1, 1.0, samples=300), _train_round(b, -1, 5.0, samples=100)
        )
        final = await a.wait_for_model(0, timeout=20)
        # (300 * 1 + 100 * 5) / 400 = 2.0
        np.testing.assert_allclose(final.weights["fc1.bias"], initial["fc1.bias"] + 2.0, rtol=1e-5)
        await a.close()
        await b.close()


async def test_round_closes_at_deadline_and_late_client_is_told(server_factory: Any) -> None:
    # Prepare: two clients, one round may close with min_clients=1 after 0.5 s
    initial = make_model(2)
    async with server_factory(rounds=2, min_clients=1, round_deadline=0.5) as srv:
        fast, slow = srv.client("fast"), srv.client("slow")
        await fast.join()
        await slow.join()
        await srv.publish_initial(initial)
        base = await slow.wait_for_model(-1, timeout=10)
        # Execute: only the fast client reports; the round closes at the deadline
        await _train_round(fast, -1, 1.0)
        after = await fast.wait_for_model(0, timeout=10)
        with pytest.raises(StaleUpdateError, match="round 1 closed without this update"):
            await slow.push(_shifted(base.weights, 9.0), base_version=base.version, num_samples=1)
        status = await slow.status()
        # Assert: version 1 is the fast client's model alone, slow is told it missed round 1
        assert after.version == 1
        np.testing.assert_allclose(after.weights["fc2.weight"], initial["fc2.weight"] + 1.0)
        assert status.missed_rounds == [1] and status.registered
        # ...and the slow client takes part in round 2 normally
        await slow.push(_shifted(after.weights, 1.0), base_version=1, num_samples=1)
        await fast.close()
        await slow.close()


async def test_round_does_not_wait_for_a_client_that_left(server_factory: Any) -> None:
    initial = make_model(3)
    async with server_factory(rounds=1, min_clients=1, round_deadline=600) as srv:
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        await srv.publish_initial(initial)
        await _train_round(a, -1, 1.0)
        assert (await a.status()).global_version == 0  # still waiting for b
        await b.leave("battery low")
        final = await a.wait_for_model(0, timeout=10)
        assert final.version == 1 and final.run_complete
        await a.close()
        await b.close()


async def test_initial_model_from_file_and_health_service(
    server_factory: Any, tmp_path: Any
) -> None:
    path = tmp_path / "init.npz"
    np.savez(path, **make_model(4))  # type: ignore[arg-type]
    async with server_factory(initial_model=path) as srv:
        async with grpc.aio.insecure_channel(srv.target) as channel:
            health = health_pb2_grpc.HealthStub(channel)
            reply = await health.Check(health_pb2.HealthCheckRequest(service="fedrl.v1.Federation"))
        client = srv.client("x")
        info = await client.join()
        model = await client.wait_for_model(-1, timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        assert info.global_version == 0 and model.version == 0
        np.testing.assert_array_equal(model.weights["fc1.weight"], make_model(4)["fc1.weight"])
        await client.close()


async def test_long_poll_answers_not_modified_when_nothing_new(server_factory: Any) -> None:
    async with server_factory() as srv:
        client = srv.client("x")
        await client.join()
        await srv.publish_initial(make_model(5))
        assert await client.pull(0, wait=0.2) is None
        model = await client.pull(-1)
        assert model is not None and model.version == 0
        await client.close()


async def test_a_round_waits_for_as_many_updates_as_its_robust_rule_needs(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: Krum with f = 1 aggregates 5 updates or more; min_clients says 1
    model = make_model(2)
    with caplog.at_level(logging.INFO, logger="fedserver"):
        async with server_factory(
            rounds=1, min_clients=1, strategy="krum", round_deadline=0.5
        ) as srv:
            await srv.publish_initial(model)
            robots = [srv.client(f"k{i}") for i in range(5)]
            for r in robots[:3]:
                await r.join()
            # Execute: the three robots there report; the deadline passes
            for i, r in enumerate(robots[:3]):
                await r.push(_shifted(model, 0.1 * (i + 1)), base_version=0, num_samples=1)
            await asyncio.sleep(1.5)
            waiting = srv.coordinator.status()
            for i, r in enumerate(robots[3:], start=3):
                await r.join()
                await r.push(_shifted(model, 0.1 * (i + 1)), base_version=0, num_samples=1)
            final = await robots[0].wait_for_model(0, timeout=10)
            for r in robots:
                await r.close()
    # Assert: the round waited (no failed aggregation of 3, said so), then closed with 5
    events = {r.getMessage(): r.__dict__.get("fedrl_fields", {}) for r in caplog.records}
    assert waiting.global_version == 0 and waiting.pending_updates == 3
    assert "aggregation_failed" not in events
    assert events["round_minimum"]["rule_needs"] == 5
    assert events["deadline_passed"]["rule_needs"] == 5
    assert final.version == 1
