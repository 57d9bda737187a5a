"""Transport and identity: TLS off loopback, mTLS identities, tokens, revocation without a
restart. Every server here listens on 127.0.0.1 (one test binds 0.0.0.0 inside a private
network namespace, where only a loopback interface exists)."""

from __future__ import annotations

import asyncio
import logging
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import grpc
import pytest
from fed_helpers import make_model
from sec_helpers import assert_model, call

from fedclient.client import (
    AuthenticationError,
    CertificateError,
    ClientCredentials,
    FederationClient,
    PermissionDeniedError,
    RetryPolicy,
    TransportError,
)
from fedclient.transport import open_channel
from fedrl.v1 import federation_pb2 as pb
from fedserver.auth import CredentialDB
from fedserver.certs import init_ca, issue_robot
from fedserver.cli import main
from fedserver.config import ServerConfig


def test_a_broken_certificate_or_key_is_named_not_the_port(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Setup: a CA, its server certificate, a robot's (another key), a file that is no PEM
    certs = tmp_path / "certs"
    init_ca(certs, ["localhost", "127.0.0.1"])
    robot = issue_robot(certs, "robot-1")
    cert, key, ca = certs / "server.pem", certs / "server.key", certs / "ca.pem"
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    state = tmp_path / "state"
    cases = [
        (["--tls-cert", junk, "--tls-key", key], f"--tls-cert {junk}: not a PEM certificate"),
        (["--tls-cert", cert, "--tls-key", junk], f"--tls-key {junk}: not a PEM private key"),
        (
            ["--tls-cert", cert, "--tls-key", robot.key],
            f"--tls-key {robot.key}: does not match the certificate {cert}",
        ),
        (
            ["--tls-cert", cert, "--tls-key", key, "--client-ca", junk],
            f"--client-ca {junk}: not a PEM certificate",
        ),
        (
            ["--tls-cert", tmp_path / "gone.pem", "--tls-key", key],
            f"--tls-cert {tmp_path / 'gone.pem'}: cannot read it: No such file or directory",
        ),
    ]
    # Each: a config error (exit 2) naming the file and what is wrong with it, not the port
    for flags, message in cases:
        argv = ["--listen", "127.0.0.1:0", "--state-dir", str(state), *map(str, flags)]
        assert main(argv) == 2, flags
        err = capsys.readouterr().err
        assert err.startswith(f"fedserver: error: {message}"), err
        assert "cannot listen" not in err
    assert not state.exists()
    # With good files, a port that is taken is still reported as that
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "fedserver.cli", "--listen", f"127.0.0.1:{port}",
             "--tls-cert", str(cert), "--tls-key", str(key), "--client-ca", str(ca),
             "--state-dir", str(state)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    assert result.returncode == 1, result.stderr
    assert f"cannot listen on 127.0.0.1:{port} (address in use" in result.stderr


def _quick(srv: Any, cid: str, creds: ClientCredentials) -> FederationClient:
    from fedclient.client import RetryPolicy

    retry = RetryPolicy(initial=0.05, max_delay=0.1, max_elapsed=0.3)
    return FederationClient(srv.target, cid, credentials=creds, retry=retry, call_timeout=5)


def test_plaintext_or_no_auth_off_loopback_needs_insecure(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"refusing to listen on 0\.0\.0\.0:50051 in plaintext"):
        ServerConfig(listen="0.0.0.0:50051", state_dir=tmp_path)
    with pytest.raises(ValueError, match=r"refusing auth = 'none' on 10\.0\.0\.5:1"):
        ServerConfig(
            listen="10.0.0.5:1", auth="none", tls_cert=tmp_path / "c", tls_key=tmp_path / "k"
        )
    assert ServerConfig(listen="0.0.0.0:50051", insecure=True).insecure
    assert ServerConfig(listen="[::1]:5", auth="none").auth_mode == "none"  # loopback: allowed
    # the command line exits 2, naming the fix, before binding anything
    result = subprocess.run(
        [sys.executable, "-m", "fedserver.cli", "--listen", "0.0.0.0:0", "--state-dir",
         str(tmp_path / "s")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    assert "plaintext" in result.stderr and "--insecure" in result.stderr


@pytest.mark.skipif(shutil.which("unshare") is None, reason="needs unshare(1)")
def test_insecure_plaintext_on_a_network_address_is_logged_loudly(tmp_path: Path) -> None:
    # a private network namespace: 0.0.0.0 there reaches nothing but its own loopback
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=10)
    if probe.returncode != 0:
        pytest.skip("cannot create a network namespace here")
    port_file, log = tmp_path / "port", tmp_path / "server.log"
    script = (
        "ip link set lo up && exec "
        f"{sys.executable} -m fedserver.cli --listen 0.0.0.0:0 --insecure "
        f"--state-dir {tmp_path / 's'} --port-file {port_file}"
    )
    with open(log, "wb") as fh:
        proc = subprocess.Popen(["unshare", "-n", "sh", "-c", script], stderr=fh)
    try:
        deadline = time.monotonic() + 30
        while not port_file.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert port_file.exists(), log.read_text()
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    text = log.read_text()
    assert "event=INSECURE_PLAINTEXT" in text and "WARNING" in text
    assert "anyone on the network can read" in text


async def test_tls_with_tokens(server_factory: Any, fleet_ca: Path) -> None:
    async with server_factory(
        tls_cert=fleet_ca / "server.pem", tls_key=fleet_ca / "server.key"
    ) as srv:
        ca = (fleet_ca / "ca.pem").read_bytes()
        good = _quick(srv, "r1", ClientCredentials(tls_ca=ca, token=srv.token("r1")))
        tokenless = _quick(srv, "r1", ClientCredentials(tls_ca=ca))
        plaintext = _quick(srv, "r1", ClientCredentials(token=srv.token("r1")))
        try:
            info = await good.join()
            with pytest.raises(AuthenticationError, match="no credential"):
                await tokenless.join()
            with pytest.raises(TransportError) as plain:
                await plaintext.join()
        finally:
            for c in (good, tokenless, plaintext):
                await c.close()
    assert info.global_version == -1
    assert plain.value.code == grpc.StatusCode.UNAVAILABLE  # no TLS handshake: no service


@pytest.mark.parametrize(
    ("names", "other_ca", "reason"),
    [
        (["localhost"], False, "Hostname Verification Check failed"),
        (["127.0.0.1"], True, "CERTIFICATE_VERIFY_FAILED"),
    ],
)
async def test_a_server_certificate_that_does_not_verify_stops_the_join_naming_it(
    server_factory: Any,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    names: list[str],
    other_ca: bool,
    reason: str,
) -> None:
    # Prepare: the server's certificate is for another name than the robot uses (127.0.0.1),
    # or the robot trusts another CA
    certs, robot_ca = tmp_path / "certs", tmp_path / "robot-ca"
    init_ca(certs, names, force=True)
    if other_ca:
        init_ca(robot_ca, ["127.0.0.1"], force=True)
    caplog.set_level(logging.INFO, logger="fedclient")
    async with server_factory(tls_cert=certs / "server.pem", tls_key=certs / "server.key") as srv:
        creds = ClientCredentials(
            tls_ca=((robot_ca if other_ca else certs) / "ca.pem").read_bytes(),
            token=srv.token("r1"),
        )
        retry = RetryPolicy(initial=0.05, max_delay=0.1, max_elapsed=20)
        client = FederationClient(srv.target, "r1", credentials=creds, retry=retry)
        started = time.monotonic()
        # Execute
        try:
            with pytest.raises(CertificateError) as refused:
                await client.join()
        finally:
            await client.close()
    # Assert: no retry fixes it: stopped at once, naming the address and the reason
    assert time.monotonic() - started < 10
    message = str(refused.value)
    assert srv.target in message and reason in message and "tls_ca" in message


async def test_a_tls_server_not_up_yet_is_retried_and_the_reason_logged_once(
    fleet_ca: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        target = f"127.0.0.1:{sock.getsockname()[1]}"
    caplog.set_level(logging.INFO, logger="fedclient")
    creds = ClientCredentials(tls_ca=(fleet_ca / "ca.pem").read_bytes(), token="t")
    retry = RetryPolicy(initial=0.05, max_delay=0.1, max_elapsed=1.0)
    client = FederationClient(target, "r1", credentials=creds, retry=retry)
    try:
        with pytest.raises(TransportError) as failed:
            await client.join()
    finally:
        await client.close()
    assert not isinstance(failed.value, CertificateError) and "attempts" in str(failed.value)
    retries = [r.getMessage() for r in caplog.records if "retry" in r.getMessage()]
    assert len(retries) > 2
    # gRPC's reason on the first failure, not repeated while it stays the same
    assert "Connection refused" in retries[0]
    assert not any("Connection refused" in line for line in retries[1:])


async def test_mtls_identity_is_the_certificate_subject(
    mtls_server: Any, fleet_ca: Path, tmp_path: Path
) -> None:
    model = make_model(0)
    other_ca = tmp_path / "other"
    init_ca(other_ca, ["127.0.0.1"])
    foreign = issue_robot(other_ca, "robot-1")
    ca = (fleet_ca / "ca.pem").read_bytes()
    async with mtls_server(rounds=2) as srv:
        robot = srv.client("robot-1")
        await robot.join()
        # a client without a certificate, or with one from another CA, fails the handshake
        bare = _quick(srv, "robot-1", ClientCredentials(tls_ca=ca))
        stranger = _quick(
            srv,
            "robot-1",
            ClientCredentials(
                tls_ca=ca, tls_cert=foreign.cert.read_bytes(), tls_key=foreign.key.read_bytes()
            ),
        )
        for client in (bare, stranger):
            with pytest.raises(TransportError) as failed:
                await client.status()
            assert failed.value.code == grpc.StatusCode.UNAVAILABLE
            await client.close()
        # robot-1's certificate cannot act as robot-2, nor upload the initial model
        async with open_channel(srv.target, srv.credentials("robot-1")) as channel:
            codes = [
                await call(channel, "Join", pb.JoinRequest(client_id="robot-2")),
                await call(channel, "Leave", pb.LeaveRequest(client_id="robot-2")),
            ]
        with pytest.raises(PermissionDeniedError, match="from the operator"):
            await robot.push(model, base_version=-1, num_samples=0, initial=True)
        await srv.publish_initial(model)  # an operator certificate may
        status = srv.coordinator.status()
        await robot.close()
    assert codes == [grpc.StatusCode.PERMISSION_DENIED] * 2
    assert status.registered_clients == 1 and status.global_version == 0


async def test_revoking_a_certificate_takes_effect_without_restart(
    mtls_server: Any, fleet_ca: Path
) -> None:
    model = make_model(1)
    async with mtls_server(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        robot = srv.client("robot-9", retry=None)
        await robot.join()
        trained = {k: v + 1 for k, v in model.items()}
        await robot.push(trained, base_version=0, num_samples=1, update_id="before")
        # (min_clients 1, one robot: the update closed round 1)
        await robot.wait_for_model(0, timeout=10)
        # Execute: revoke while the server runs
        srv.revoke("robot-9")
        for _ in range(50):  # the server re-reads its credentials twice a second
            if not srv.coordinator.status("robot-9").registered:
                break
            await asyncio.sleep(0.1)
        with pytest.raises(PermissionDeniedError, match="was revoked"):
            await robot.status()
        await robot.close()
        # a certificate issued after the revocation is accepted (the stolen one is not)
        await asyncio.sleep(1.1)  # certificates carry their issue time in whole seconds
        renewed = srv.client("robot-9")
        info = await renewed.join()
        await renewed.close()
    assert info.rejoined and info.global_version == 1


async def test_revoking_a_token_deregisters_the_robot_and_drops_its_update(
    server_factory: Any,
) -> None:
    model = make_model(2)
    async with server_factory(rounds=2, min_clients=1) as srv:
        await srv.publish_initial(model)
        a, b = srv.client("a"), srv.client("b", retry=None)
        await a.join()
        await b.join()
        await b.push({k: v + 100 for k, v in model.items()}, base_version=0, num_samples=1)
        old_token = srv.token("b")
        srv.revoke("b")
        for _ in range(50):
            if srv.coordinator.status().pending_updates == 0:
                break
            await asyncio.sleep(0.1)
        with pytest.raises(PermissionDeniedError, match="revoked"):
            await b.status()
        # the round no longer waits for b; a's update closes it without b's
        await a.push({k: v + 1 for k, v in model.items()}, base_version=0, num_samples=1)
        v1 = await a.wait_for_model(0, timeout=10)
        # re-admitted: a new token works, the old one stays refused
        db = CredentialDB(srv.config.state_dir)
        new_token = db.add("b")
        db.close()
        again = _quick(srv, "b", ClientCredentials(token=new_token))
        stale = _quick(srv, "b", ClientCredentials(token=old_token))
        await again.join()
        with pytest.raises(AuthenticationError):
            await stale.join()
        for c in (a, b, again, stale):
            await c.close()
    for name, array in model.items():
        assert (v1.weights[name] == array + 1).all()  # b's +100 was dropped


async def test_unknown_callers_get_nothing(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    from sec_helpers import every_rpc

    caplog.set_level(logging.WARNING, logger="fedserver")
    model = make_model(3)
    async with server_factory(rounds=2) as srv:
        await srv.publish_initial(model)
        async with srv.channel() as channel:
            anonymous = {m: await call(channel, m, r) for m, r in every_rpc(model, "a")}
            forged = {
                m: await call(channel, m, r, (("authorization", "Bearer fedrl_guessed"),))
                for m, r in every_rpc(model, "a")
            }
        await assert_model(srv, 0, model)
        registered = srv.coordinator.status().registered_clients
    service = pb.DESCRIPTOR.services_by_name["Federation"]
    assert set(anonymous) == {m.name for m in service.methods}  # every RPC was tried
    # the server refused every call as unauthenticated ...
    refused = [r for r in caplog.records if r.getMessage() == "request_rejected"]
    assert [getattr(r, "fedrl_fields", {}).get("code") for r in refused] == ["UNAUTHENTICATED"] * (
        len(anonymous) + len(forged)
    )
    # ... and said so, except that a call still writing its request when the refusal comes
    # may read INTERNAL instead (grpc.aio, grpc/grpc#36066)
    for seen in (anonymous, forged):
        for method, code in seen.items():
            racing = method in ("UploadUpdate", "Exchange") and code == grpc.StatusCode.INTERNAL
            assert code == grpc.StatusCode.UNAUTHENTICATED or racing, (method, code)
    assert registered == 0
