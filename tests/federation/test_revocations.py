"""Revoked credentials and what their robots sent: revocations the server did not see happen
(made while it was down) are applied when it starts, a revocation that could not be written is
tried again, and an update id is its robot's alone; refused calls do not flood the log. Real
gRPC on 127.0.0.1."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import grpc
import pytest
from fed_helpers import make_model

from fedclient.client import ClientCredentials
from fedserver.auth import CredentialDB


def _plus(model: dict[str, Any], delta: float) -> dict[str, Any]:
    return {k: v + delta for k, v in model.items()}


async def test_a_revocation_made_while_the_server_was_down_applies_when_it_starts(
    server_factory: Any,
) -> None:
    # Prepare: robots a and b; a's update (+100) waits for b's in the open round
    model = make_model(31)
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        await srv.publish_initial(model)
        b_token = srv.token("b")
        async with srv.client("a") as a, srv.client("b") as b:
            await a.join()
            await b.join()
            await a.push(_plus(model, 100.0), base_version=0, num_samples=1)
        state_dir = srv.config.state_dir
    # Execute: the operator revokes a while the server is down; it starts again
    db = CredentialDB(state_dir)
    db.revoke("a")
    db.close()
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        status = srv.coordinator.status()
        robot = srv.client("b", credentials=ClientCredentials(token=b_token))
        async with robot as b:
            await b.push(_plus(model, 1.0), base_version=0, num_samples=1)
            v1 = await b.wait_for_model(0, timeout=10)
    # Assert: a's update was dropped and a deregistered at start; the round closed on b's
    assert status.pending_updates == 0 and status.registered_clients == 1
    for name, array in model.items():
        assert (v1.weights[name] == array + 1).all()


async def test_what_a_robot_sent_with_a_new_credential_survives_the_old_ones_revocation(
    server_factory: Any,
) -> None:
    # Prepare: a's first credential was revoked, and a came back with a new one and sent an
    # update with it; then the server stops
    model = make_model(32)
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        await srv.publish_initial(model)
        srv.token("a")
        srv.revoke("a")
        async with srv.client("a") as a, srv.client("b") as b:  # (a: a new token)
            await b.join()
            await a.join()
            await a.push(_plus(model, 2.0), base_version=0, num_samples=1)
        await asyncio.sleep(0.6)  # the server saw the revocation long before a came back
        # Execute: the server restarts
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        status = srv.coordinator.status()
    # Assert: a's update, sent with the new credential, is still pending
    assert status.pending_updates == 1


async def test_a_revocation_that_could_not_be_written_is_tried_again(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: the state store fails once when the revocation deregisters a robot
    caplog.set_level(logging.ERROR, logger="fedserver")
    model = make_model(33)
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        await srv.publish_initial(model)
        async with srv.client("a") as a, srv.client("b") as b:
            await a.join()
            await b.join()
            await a.push(_plus(model, 100.0), base_version=0, num_samples=1)
            real = srv.store.deactivate_client
            failures = [OSError(5, "Input/output error")]

            def deactivate(client_id: str) -> None:
                if failures:
                    raise failures.pop()
                real(client_id)

            monkeypatch.setattr(srv.store, "deactivate_client", deactivate)
            # Execute: a is revoked; the first attempt meets the disk error
            srv.revoke("a")
            for _ in range(60):
                if srv.coordinator.status().pending_updates == 0:
                    break
                await asyncio.sleep(0.1)
            status = srv.coordinator.status()
    # Assert: it failed once (logged), then went through
    assert "revoke_failed" in caplog.text and not failures
    assert status.pending_updates == 0 and status.registered_clients == 1


async def test_an_update_id_belongs_to_the_robot_that_sent_it(server_factory: Any) -> None:
    # Prepare: a's update under the id "shared"
    model = make_model(34)
    async with server_factory(rounds=2, min_clients=1, norm_bound=0) as srv:
        await srv.publish_initial(model)
        async with srv.client("a") as a, srv.client("b", retry=None) as b:
            await a.join()
            await b.join()
            await a.push(_plus(model, 1.0), base_version=0, num_samples=1, update_id="shared")
            # Execute: b sends its own update under a's id
            with pytest.raises(Exception, match="belongs to another client") as refused:
                await b.push(_plus(model, 3.0), base_version=0, num_samples=1, update_id="shared")
            # ... and under an id of its own, which counts
            await b.push(_plus(model, 3.0), base_version=0, num_samples=1)
            v1 = await a.wait_for_model(0, timeout=10)
    # Assert: b was told (not answered as a duplicate of a's), and both updates counted
    assert refused.value is not None
    for name, array in model.items():
        assert v1.weights[name] == pytest.approx(array + 2.0, abs=1e-5)


async def test_a_flood_of_refused_calls_does_not_flood_the_log(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a caller with a guessed token
    from sec_helpers import call

    from fedrl.v1 import federation_pb2 as pb

    caplog.set_level(logging.WARNING, logger="fedserver")
    forged = (("authorization", "Bearer fedrl_guessed"),)
    async with server_factory(rounds=1) as srv, srv.channel() as channel:
        # Execute: 400 refused calls as fast as it can, then a pause, then one more
        for _ in range(400):
            await call(channel, "GetStatus", pb.StatusRequest(client_id="x"), forged)
        logged_in_flood = len([r for r in caplog.records if r.getMessage() == "request_rejected"])
        await asyncio.sleep(0.2)
        code = await call(channel, "GetStatus", pb.StatusRequest(client_id="x"), forged)
    lines = [r for r in caplog.records if r.getMessage() == "request_rejected"]
    # Assert: the burst and the steady rate's few, not 400; the lines logged say how many
    # were not, so that every refusal is accounted for
    assert 200 <= logged_in_flood < 400
    not_logged = sum(getattr(r, "fedrl_fields", {}).get("not_logged_before", 0) for r in lines)
    assert not_logged > 0 and len(lines) + not_logged == 401
    assert code == grpc.StatusCode.UNAUTHENTICATED  # (every call was refused all the same)
