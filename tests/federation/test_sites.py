"""Sites (``fedserver --upstream``): a site server is a robot of a global server.

Real gRPC on 127.0.0.1 throughout: a global server, two site servers (in-process, or one of
them a ``fedserver`` subprocess that is SIGKILLed), three light robots per site that send
fixed updates with fixed sample counts, and for comparison one flat server of the same six
robots. Sample-weighted FedAvg at both levels must give the flat server's model.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import LiveServer, Model, make_model
from live_server import running
from live_server import until as _until

from fedclient.client import FederationClient, StaleUpdateError
from fedserver.cli import build_parser, config_from_args
from fedserver.config import ServerConfig, UpstreamConfig, build_config

SITES = {"site-a": ["a1", "a2", "a3"], "site-b": ["b1", "b2", "b3"]}
ROBOTS = [r for robots in SITES.values() for r in robots]
SAMPLES = {r: 10 * (i + 1) for i, r in enumerate(ROBOTS)}  # 10..60: weighting matters
WEIGHTED: dict[str, Any] = {"strategy": "fedavg", "strategy_params": {"weighted": True}}


def delta(robot: str, round_: int) -> Model:
    """The fixed change robot ``robot`` makes in round ``round_`` (same in every topology)."""
    seed = 1000 * round_ + ROBOTS.index(robot)
    return {k: v * np.float32(0.5) for k, v in make_model(seed).items()}


def expected(initial: Model, rounds: int) -> Model:
    """Flat sample-weighted FedAvg of the fixed updates, in float64."""
    model = {k: v.astype(np.float64) for k, v in initial.items()}
    total = sum(SAMPLES.values())
    for r in range(1, rounds + 1):
        model = {
            k: v + sum(SAMPLES[c] * delta(c, r)[k].astype(np.float64) for c in ROBOTS) / total
            for k, v in model.items()
        }
    return model


async def robot_round(client: FederationClient, after: int, round_: int) -> int:
    """Pull the version after ``after``, push this round's fixed update on it."""
    model = await client.wait_for_model(after, timeout=60)
    weights = {k: v + delta(client.client_id, round_)[k] for k, v in model.weights.items()}
    await client.push(weights, base_version=model.version, num_samples=SAMPLES[client.client_id])
    return model.version


async def robot(client: FederationClient, rounds: int) -> Model:
    """A light robot: ``rounds`` rounds of its fixed updates, then the final model."""
    async with client:
        await client.join()
        held = -1
        for r in range(1, rounds + 1):
            held = await robot_round(client, held, r)
        final = await client.wait_for_model(held, timeout=60)
        assert final.run_complete
        await client.leave("done")
        return {k: np.asarray(v) for k, v in final.weights.items()}


def site_config(state: Path, upstream: LiveServer, site: str, **extra: Any) -> ServerConfig:
    link = UpstreamConfig(
        address=upstream.target,
        token_file=upstream.token_file(site),
        poll=2.0,
        retry_max_delay=0.5,
    )
    return ServerConfig(
        state_dir=state,
        listen="127.0.0.1:0",
        upstream=link,
        **{"min_clients": len(SITES[site]), **WEIGHTED, **extra},
    )


async def flat_run(state: Path, initial: Model, rounds: int) -> Model:
    """One server, the six robots, the same updates."""
    config = ServerConfig(
        state_dir=state, listen="127.0.0.1:0", rounds=rounds, min_clients=6, **WEIGHTED
    )
    async with running(config) as flat:
        await flat.publish_initial(initial)
        finals = await asyncio.gather(*(robot(flat.client(r), rounds) for r in ROBOTS))
    return finals[0]


async def test_two_sites_give_the_flat_servers_model(tmp_path: Path) -> None:
    # Prepare: a global server of 2 sites x 3 robots, 2 rounds; the flat reference
    initial = make_model(0)
    flat = await flat_run(tmp_path / "flat", initial, rounds=2)
    global_cfg = ServerConfig(
        state_dir=tmp_path / "global", listen="127.0.0.1:0", rounds=2, min_clients=2, **WEIGHTED
    )
    async with running(global_cfg) as top:
        await top.publish_initial(initial)
        async with (
            running(site_config(tmp_path / "site-a", top, "site-a")) as a,
            running(site_config(tmp_path / "site-b", top, "site-b")) as b,
        ):
            # Execute: every robot runs against its own site only
            sites = {"site-a": a, "site-b": b}
            finals = await asyncio.gather(
                *(robot(sites[s].client(r), 2) for s, robots in SITES.items() for r in robots)
            )
            site_versions = [a.coordinator.version, b.coordinator.version]
            site_rounds = [a.coordinator.config.rounds, b.coordinator.config.rounds]
        status = top.coordinator.status()
        top_final: Model = {k: np.asarray(v) for k, v in top.store.load_model(2).items()}
        top_v1_bias = np.asarray(top.store.load_model(1)["fc1.bias"])
    # Assert: the global model is flat weighted FedAvg; every robot got exactly it
    want = expected(initial, 2)
    for name in initial:
        np.testing.assert_allclose(flat[name], want[name], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(top_final[name], flat[name], rtol=1e-6, atol=1e-6)
        for final in finals:
            np.testing.assert_array_equal(final[name], top_final[name])
    uniform = {  # (a weighting bug would have given the plain mean)
        k: initial[k] + sum(delta(c, 1)[k] for c in ROBOTS) / 6 for k in initial
    }
    assert not np.allclose(top_v1_bias, uniform["fc1.bias"], atol=1e-3)
    assert status.global_version == 2 and status.state == "complete"
    assert status.registered_clients == 0  # both sites left once the run was complete
    assert site_versions == [2, 2] and site_rounds == [2, 2]  # (the site's default is 4)


async def test_a_closed_site_round_refuses_late_updates_until_the_upstream_moves_on(
    tmp_path: Path,
) -> None:
    # Prepare: a global server waiting for 2 sites; site A's 2 robots report (min_clients 2,
    # a third robot is registered but never reports), so A's round closes at its deadline
    initial = make_model(0)
    global_cfg = ServerConfig(
        state_dir=tmp_path / "global", listen="127.0.0.1:0", rounds=1, min_clients=2, **WEIGHTED
    )
    async with running(global_cfg) as top:
        await top.publish_initial(initial)
        cfg = site_config(tmp_path / "site-a", top, "site-a", round_deadline=0.5)
        cfg = replace(cfg, min_clients=2)
        async with running(cfg) as a:
            clients = [a.client(r) for r in SITES["site-a"]]
            for c in clients:
                await c.join()
            for c in clients[:2]:
                await robot_round(c, -1, 1)
            for _ in range(200):  # bounded: the deadline is 0.5 s
                if a.upstream is not None and a.upstream.sealed is not None:
                    break
                await asyncio.sleep(0.05)
            sealed = a.upstream.sealed if a.upstream is not None else None
            # Execute: the late robot uploads while the round waits for the upstream
            late = clients[2]
            model = await late.wait_for_model(-1, timeout=10)
            with pytest.raises(StaleUpdateError, match="closed at this site"):
                await late.push(model.weights, base_version=0, num_samples=5)
            await _until(lambda: top.coordinator.status().pending_updates == 1, "the push")
            top_status = top.coordinator.status()
            for c in clients:
                await c.close()
    # Assert: sealed with both reporters' samples, acknowledged upstream as one update
    assert sealed is not None and sealed.base_version == 0
    assert sealed.num_samples == SAMPLES["a1"] + SAMPLES["a2"]
    assert len(sealed.applied) == 2 and sealed.missed == ("a3",)
    assert top_status.global_version == 0 and top_status.pending_updates == 1


def build_parser_config(argv: list[str]) -> ServerConfig:
    return config_from_args(build_parser().parse_args(argv))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_an_unreachable_upstream_is_logged_and_retried_not_a_hang(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: an upstream address where nothing listens
    caplog.set_level(logging.WARNING, logger="fedserver")
    token = tmp_path / "site.token"
    token.write_text("not-checked-by-anyone\n")
    link = UpstreamConfig(
        address=f"127.0.0.1:{_free_port()}",
        token_file=token,
        call_timeout=1.0,
        retry_max_delay=0.2,
    )
    config = ServerConfig(state_dir=tmp_path / "site", listen="127.0.0.1:0", upstream=link)
    # Execute: the site serves meanwhile; its robots see no model yet
    site = LiveServer(config)
    await site.start()
    try:
        failures: list[logging.LogRecord] = []
        for _ in range(200):  # bounded: a refused connection fails at once
            failures = [r for r in caplog.records if r.getMessage() == "upstream_unreachable"]
            if len(failures) >= 2:
                break
            await asyncio.sleep(0.05)
        async with site.client("r1") as r1:
            await r1.join()
            status = await r1.status()
    finally:
        await asyncio.wait_for(site.stop(), timeout=10)  # stops promptly, mid-retry
    # Assert: each failed attempt logged with the address, the call and the retry pause
    assert len(failures) >= 2
    fields = getattr(failures[0], "fedrl_fields", {})
    assert fields["upstream"] == link.address and fields["call"] == "join"
    assert fields["retry_in"] > 0 and "UNAVAILABLE" in fields["error"]
    assert status.state == "waiting_for_model" and status.global_version == -1


def test_upstream_options_from_toml_and_flags(tmp_path: Path) -> None:
    # Prepare: a server file with an [upstream] table, relative credential paths
    (tmp_path / "server.toml").write_text(
        '[server]\nmin_clients = 3\n[upstream]\naddress = "127.0.0.1:7000"\n'
        'token_file = "site.token"\npoll = 5.0\n'
    )
    # Execute
    from_file = build_config(tmp_path / "server.toml", {})
    flagged = build_config(
        tmp_path / "server.toml", {"upstream": {"address": "127.0.0.1:7001", "client_id": "s"}}
    )
    # Assert: paths relative to the file, flags override key by key
    assert from_file.upstream is not None
    assert from_file.upstream.token_file == (tmp_path / "site.token").resolve()
    assert from_file.upstream.poll == 5.0
    assert flagged.upstream is not None and flagged.upstream.address == "127.0.0.1:7001"
    assert flagged.upstream.token_file == from_file.upstream.token_file
    assert flagged.upstream.client_id == "s"
    assert build_config(None, {"upstream": {"address": None}}).upstream is None
    args = build_parser().parse_args(
        ["--upstream", "127.0.0.1:7002", "--upstream-token-file", "t", "--upstream-id", "s2"]
    )
    cli = config_from_args(args).upstream
    assert cli is not None and cli.address == "127.0.0.1:7002"
    assert cli.token_file == Path("t") and cli.client_id == "s2"
    (tmp_path / "bad.toml").write_text('[upstream]\naddress = "127.0.0.1:1"\ntoken = "x"\n')
    with pytest.raises(ValueError, match=r"bad.toml: unknown key\(s\) \[upstream\].token"):
        build_config(tmp_path / "bad.toml", {})
    with pytest.raises(ValueError, match="address is missing"):
        build_parser_config(["--upstream-token-file", "t"])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"address": "global.example:50051"}, "refusing a plaintext connection"),
        ({"address": "nowhere"}, "HOST:PORT"),
        ({"address": "127.0.0.1:1", "tls_cert": Path("c.pem")}, "go together"),
        ({"address": "127.0.0.1:1", "poll": 0.0}, "poll"),
    ],
)
def test_bad_upstream_options_are_refused(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        UpstreamConfig(**kwargs)


def test_a_site_takes_no_initial_model(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="takes its model from upstream"):
        ServerConfig(
            initial_model=tmp_path / "init.npz", upstream=UpstreamConfig(address="127.0.0.1:1")
        )


async def restartable_global(
    state: Path, initial: Model, **options: Any
) -> tuple[LiveServer, ServerConfig]:
    """A started global server (2 rounds, weighted FedAvg, ``options``) with ``initial``
    published, and its config pinned to the port it took, so that a server started from it
    again answers there."""
    config = ServerConfig(state_dir=state, listen="127.0.0.1:0", rounds=2, **WEIGHTED, **options)
    top = LiveServer(config)
    await top.start()
    await top.publish_initial(initial)
    port = top.server.port if top.server is not None else 0
    return top, replace(config, listen=f"127.0.0.1:{port}")


async def test_a_site_server_killed_before_and_after_its_push_loses_nothing(
    tmp_path: Path, server_process: Any
) -> None:
    """Round 1: the upstream is down when site A seals; A is SIGKILLed before it could send.
    Round 2: A is SIGKILLed after the upstream acknowledged its aggregate. Both times A
    restarts from its state directory and the global model is the flat one."""
    # Prepare: the global server (in-process, restarted on the same port), site B in-process,
    # site A a `fedserver --config site-a.toml` subprocess
    initial = make_model(0)
    flat = await flat_run(tmp_path / "flat", initial, rounds=2)
    top, global_cfg = await restartable_global(tmp_path / "global", initial, min_clients=2)
    (tmp_path / "site-a.toml").write_text(
        '[server]\nmin_clients = 3\n[strategy]\nname = "fedavg"\nweighted = true\n'
        f'[upstream]\naddress = "{top.target}"\n'
        f'token_file = "{top.token_file("site-a")}"\npoll = 2.0\nretry_max_delay = 0.5\n'
    )
    state_a = tmp_path / "site-a"
    toml = str(tmp_path / "site-a.toml")
    a = server_process(["--config", toml, "--listen", "127.0.0.1:0", "--state-dir", str(state_a)])
    a.start()
    b = LiveServer(site_config(tmp_path / "site-b", top, "site-b"))
    await b.start()
    b_robots = [b.client(r) for r in SITES["site-b"]]
    sealed = state_a / "upstream" / "sealed.json"
    try:
        for c in b_robots:
            await c.join()

        async def a_round(round_: int, after: int) -> None:
            for r in SITES["site-a"]:
                async with a.client(r) as c:
                    await c.join()
                    await robot_round(c, after, round_)

        # Execute round 1: the upstream goes down, A's robots report, A seals, A is killed
        async with a.client("a1") as probe:
            await probe.join()
            await probe.wait_for_model(-1, timeout=30)  # A serves the upstream's version 0
        await top.stop()
        await a_round(1, -1)
        await _until(sealed.exists, "site A to seal round 1")
        a.kill()
        top = LiveServer(global_cfg)
        await top.start()
        a.start()  # sends its sealed round 1 (never acknowledged) again
        await asyncio.gather(*(robot_round(c, -1, 1) for c in b_robots))
        # Execute round 2: A's aggregate is acknowledged upstream, then A is killed
        await a_round(2, 0)
        await _until(lambda: top.coordinator.status().pending_updates == 1, "A's round 2")
        a.kill()
        a.start()  # sends its sealed round 2 again: a duplicate upstream
        await asyncio.gather(*(robot_round(c, 0, 2) for c in b_robots))
        finals = []
        for r in SITES["site-a"]:
            async with a.client(r) as c:
                finals.append(await c.wait_for_model(1, timeout=60))
        for c in b_robots:
            finals.append(await c.wait_for_model(1, timeout=60))
        top_final: Model = {k: np.asarray(v) for k, v in top.store.load_model(2).items()}
    finally:
        for c in b_robots:
            await c.close()
        await b.stop()
        a.kill()
        await top.stop()
    # Assert: the global model is the one without restarts; every robot got it
    for name in initial:
        np.testing.assert_allclose(top_final[name], flat[name], rtol=1e-6, atol=1e-6)
        for final in finals:
            assert final.version == 2 and final.run_complete
            np.testing.assert_array_equal(np.asarray(final.weights[name]), top_final[name])
    log = a.log.read_text()
    assert log.count("event=site_aggregate_loaded") == 2
    assert "event=site_aggregate_sent" in log and "duplicate=True" in log
    assert not sealed.exists()


async def test_with_an_asynchronous_upstream_a_site_finishes_its_round_before_moving_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: an async upstream (FedBuff, a version per update) with site A (2 robots) and
    # one robot of its own; A's round is half reported when the upstream moves on
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    global_cfg = ServerConfig(
        state_dir=tmp_path / "global",
        listen="127.0.0.1:0",
        rounds=3,
        strategy="fedbuff",
        strategy_params={"buffer_size": 1},
    )
    async with running(global_cfg) as top:
        await top.publish_initial(initial)
        cfg = replace(site_config(tmp_path / "site-a", top, "site-a"), min_clients=2)
        async with running(cfg) as a, top.client("b1") as solo:  # (b1: a robot of its own)
            a1, a2 = a.client("a1"), a.client("a2")
            for c in (a1, a2, solo):
                await c.join()
            await robot_round(a1, -1, 1)
            await robot_round(solo, -1, 1)  # the upstream publishes version 1 without A

            def deferred() -> bool:
                return any(r.getMessage() == "upstream_version_deferred" for r in caplog.records)

            await _until(deferred, "site A to hold version 1 back")
            # Execute: A's second robot reports on version 0 (the site still serves it)
            await robot_round(a2, -1, 1)
            model = await a1.wait_for_model(0, timeout=30)
            left = a.store.pending_updates()
            top_v1 = top.store.load_model(1)
            top_v2 = top.store.load_model(2)
            site_version = a.coordinator.version
            await a1.close()
            await a2.close()
    # Assert: A's round reached the upstream (version 2 is v1 moved by the site's delta) and A
    # went straight to the newest version, its robots' updates applied, none dropped
    assert model.version == 2 and site_version == 2
    adopted = [
        getattr(r, "fedrl_fields", {})
        for r in caplog.records
        if r.getMessage() == "upstream_version"
    ]
    assert adopted[-1] == {"version": 2, "round": 1, "applied": 2, "dropped": 0, "complete": False}
    assert left == []
    assert not np.allclose(top_v2["fc1.bias"], top_v1["fc1.bias"])
    np.testing.assert_array_equal(np.asarray(model.weights["fc1.bias"]), top_v2["fc1.bias"])


async def test_a_site_authenticates_upstream_with_its_robot_certificate(
    tmp_path: Path, mtls_server: Any, fleet_ca: Path
) -> None:
    # Prepare: an mTLS global server; the site holds the fleet's CA and a robot certificate
    # for "site-a" (fedserver certs robot site-a), and no token
    from fedserver.certs import issue_robot

    initial = make_model(0)
    cert = issue_robot(fleet_ca, "site-a")
    async with mtls_server(state_dir=tmp_path / "global", rounds=1, **WEIGHTED) as top:
        await top.publish_initial(initial)
        link = UpstreamConfig(
            address=f"localhost:{top.server.port if top.server else 0}",
            tls_ca=fleet_ca / "ca.pem",
            tls_cert=cert.cert,
            tls_key=cert.key,
        )
        config = ServerConfig(
            state_dir=tmp_path / "site-a",
            listen="127.0.0.1:0",
            min_clients=3,
            upstream=link,
            **WEIGHTED,
        )
        # Execute: one round of site A's three robots
        async with running(config) as a:
            finals = await asyncio.gather(*(robot(a.client(r), 1) for r in SITES["site-a"]))
        clients = {c.client_id: c for c in top.store.clients()}
    # Assert: the upstream knows the site by its certificate's name; the model is the
    # weighted mean of the site's three robots
    assert set(clients) == {"site-a"} and clients["site-a"].capabilities["kind"] == "site"
    total = sum(SAMPLES[r] for r in SITES["site-a"])
    for name in initial:
        want = initial[name] + sum(SAMPLES[r] * delta(r, 1)[name] for r in SITES["site-a"]) / total
        np.testing.assert_allclose(finals[0][name], want, rtol=1e-6, atol=1e-6)


def test_a_sites_rounds_become_tensorboard_scalars(tmp_path: Path) -> None:
    # Prepare: the --tensorboard handler on a logger of its own
    from tb_helpers import scalars

    from fedserver.logfmt import log_event
    from fedserver.tracking import attach

    logger = logging.getLogger(f"fedserver.test.{tmp_path.name}")
    logger.setLevel(logging.INFO)
    handler = attach(tmp_path / "tb", logger)
    # Execute: a site's events (it publishes no "aggregated" event of its own)
    try:
        log_event(logger, "update_accepted", client="a1", m_mean_return=2.0)
        log_event(logger, "site_round_closed", round=1, updates=3, missed="a4", seconds=0.1)
        log_event(logger, "site_round_closed", round=2, updates=2, missed="-", seconds=0.1)
    finally:
        logger.removeHandler(handler)
        handler.close()
    # Assert: one point per site round
    got = scalars(tmp_path / "tb")
    assert got["round/participants"] == [(1, 3.0), (2, 2.0)]
    assert got["round/missed_clients"] == [(1, 1.0), (2, 0.0)]
    assert got["clients/mean_return"] == [(1, 2.0)]


async def test_a_refused_site_credential_is_logged_as_such_and_retried(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a global server; the site's token was never issued there
    caplog.set_level(logging.WARNING, logger="fedserver")
    async with running(ServerConfig(state_dir=tmp_path / "global", listen="127.0.0.1:0")) as top:
        token = tmp_path / "wrong.token"
        token.write_text("fedrl-not-a-token\n")
        link = UpstreamConfig(address=top.target, token_file=token, retry_max_delay=0.2)
        # Execute
        async with running(
            ServerConfig(state_dir=tmp_path / "site", listen="127.0.0.1:0", upstream=link)
        ):
            refused: list[logging.LogRecord] = []
            for _ in range(200):  # bounded
                refused = [r for r in caplog.records if r.getMessage() == "upstream_refused"]
                if len(refused) >= 2:
                    break
                await asyncio.sleep(0.05)
    # Assert: an error naming the refusal, retried (the operator may fix the credential)
    assert len(refused) >= 2 and refused[0].levelno == logging.ERROR
    fields = getattr(refused[0], "fedrl_fields", {})
    assert fields["call"] == "join" and "UNAUTHENTICATED" in fields["error"]


async def test_when_the_upstream_round_closes_without_a_site_the_site_moves_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: a global server whose rounds close 0.5 s after their deadline with one site;
    # site B (one robot) reports, site A (three robots) has one report when the round closes
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    global_cfg = ServerConfig(
        state_dir=tmp_path / "global",
        listen="127.0.0.1:0",
        rounds=2,
        round_deadline=0.5,
        **WEIGHTED,
    )
    async with running(global_cfg) as top:
        await top.publish_initial(initial)
        b_cfg = replace(site_config(tmp_path / "site-b", top, "site-b"), min_clients=1)
        async with (
            running(site_config(tmp_path / "site-a", top, "site-a")) as a,
            running(b_cfg) as b,
            a.client("a1") as a1,
            a.client("a2") as a2,
            b.client("b1") as b1,
        ):
            for c in (a1, a2, b1):
                await c.join()
            await robot_round(a1, -1, 1)
            await robot_round(b1, -1, 1)  # B's round closes at once (its only robot)
            # Execute: the global round closes at its deadline without A
            model = await a2.wait_for_model(0, timeout=30)
            with pytest.raises(StaleUpdateError):
                await a2.push(model.weights, base_version=0, num_samples=5)
            top_v1: Model = dict(top.store.load_model(1))
            left = a.store.pending_updates()
    # Assert: version 1 is B's robot alone; A serves it, its robot's update for round 1 dropped
    for name in initial:
        np.testing.assert_allclose(top_v1[name], initial[name] + delta("b1", 1)[name], rtol=1e-6)
    assert model.version == 1
    adopted = [
        getattr(r, "fedrl_fields", {})
        for r in caplog.records
        if r.getMessage() == "upstream_version" and getattr(r, "fedrl_fields", {})["version"] == 1
    ]
    assert {"applied": 0, "dropped": 1} in [
        {"applied": f["applied"], "dropped": f["dropped"]} for f in adopted
    ]
    assert left == []


async def sampled_robot(client: FederationClient) -> list[int]:
    """A light robot of a sampling site: for each version, push this round's fixed update if
    the site selected it, else wait for the next version; returns the rounds it trained."""
    trained: list[int] = []
    async with client:
        await client.join()
        version = -1
        while True:
            model = await client.wait_for_model(version, timeout=60)
            if model.run_complete:
                await client.leave("done")
                return trained
            status = await client.status()
            if status.global_version == model.version and not status.not_selected:
                round_ = model.version + 1
                weights = {
                    k: v + delta(client.client_id, round_)[k] for k, v in model.weights.items()
                }
                await client.push(
                    weights, base_version=model.version, num_samples=SAMPLES[client.client_id]
                )
                trained.append(round_)
            version = model.version


async def test_a_sampling_site_pushes_the_aggregate_of_its_cohort_each_round(
    tmp_path: Path,
) -> None:
    # Prepare: a global server with one site that samples 2 of its 3 robots per round
    initial, rounds = make_model(0), 3
    global_cfg = ServerConfig(
        state_dir=tmp_path / "global", listen="127.0.0.1:0", rounds=rounds, min_clients=1,
        **WEIGHTED,
    )  # fmt: skip
    async with running(global_cfg) as top:
        await top.publish_initial(initial)
        site = site_config(
            tmp_path / "site-a", top, "site-a", min_clients=2, sample=2, sample_seed=5,
            round_deadline=600,
        )  # fmt: skip
        async with running(site) as a:
            # Execute
            robots = SITES["site-a"]
            trained = await asyncio.gather(*(sampled_robot(a.client(r)) for r in robots))
        models = {v: top.store.load_model(v) for v in range(rounds + 1)}
    # Assert: every round trained exactly two robots, the draw varied, and each global
    # version is the sample-weighted mean of that round's cohort's updates
    cohorts = {r: {c for c, t in zip(robots, trained, strict=True) if r in t}
               for r in range(1, rounds + 1)}  # fmt: skip
    assert all(len(c) == 2 for c in cohorts.values()), cohorts
    assert len({frozenset(c) for c in cohorts.values()}) > 1, cohorts
    for r, cohort in cohorts.items():
        total = sum(SAMPLES[c] for c in cohort)
        for name in initial:
            step = sum(SAMPLES[c] * delta(c, r)[name].astype(np.float64) for c in cohort)
            want: np.ndarray = np.asarray(models[r - 1][name], np.float64) + step / total
            np.testing.assert_allclose(np.asarray(models[r][name]), want, rtol=1e-5, atol=1e-6)


async def _global_back(
    global_cfg: ServerConfig, site: LiveServer
) -> tuple[LiveServer, dict[str, Any], dict[str, Any]]:
    """Start the global server again; once ``site`` adopted version 1, the strategy state it
    committed with it and the one it holds."""
    top = LiveServer(global_cfg)
    await top.start()
    try:
        # (the coordinator's version, not the store's: memory follows the commit, and the
        # store shows the version while its worker thread hands back)
        await _until(lambda: site.coordinator.version == 1, "the site to adopt version 1")
    except BaseException:
        await top.stop()
        raise
    return top, dict(site.store.load_strategy_state(1)), site.coordinator.strategy.state_dict()


async def test_a_site_restarted_with_its_round_sealed_keeps_its_strategys_state(
    tmp_path: Path,
) -> None:
    """A site with server momentum (FedAvgM) seals round 1 while the upstream is down, and
    restarts: the version it commits once the upstream is back carries its round's momentum
    (m = 0.9 * 0 + g, the site's weighted mean delta), not the state from before the round."""
    # Prepare: the global server (restarted on the same port), site A in-process
    initial = make_model(0)
    top, global_cfg = await restartable_global(tmp_path / "global", initial, min_clients=1)
    momentum = {"strategy": "fedavgm", "strategy_params": {"weighted": True}}
    config = site_config(tmp_path / "site-a", top, "site-a", **momentum)
    site = LiveServer(config)
    await site.start()
    sealed = tmp_path / "site-a" / "upstream" / "sealed.json"
    try:
        async with site.client("a1") as probe:
            await probe.join()
            await probe.wait_for_model(-1, timeout=30)
        await top.stop()
        # Execute: round 1 sealed with the upstream down, then the site restarts
        for r in SITES["site-a"]:
            async with site.client(r) as c:
                await c.join()
                await robot_round(c, -1, 1)
        await _until(sealed.exists, "site A to seal round 1")
        await site.stop()
        site = LiveServer(config)
        await site.start()
        top, state, in_memory = await _global_back(global_cfg, site)
    finally:
        await site.stop()
        await top.stop()
    # Assert
    robots = SITES["site-a"]
    total = sum(SAMPLES[r] for r in robots)
    for i, name in enumerate(initial):
        g = np.zeros(initial[name].shape)
        for r in robots:
            g += SAMPLES[r] * delta(r, 1)[name].astype(np.float64) / total
        np.testing.assert_allclose(np.asarray(state[f"opt.m.{i}"], np.float64), g, rtol=1e-5)
        np.testing.assert_array_equal(in_memory[f"opt.m.{i}"], state[f"opt.m.{i}"])
    assert not sealed.exists()
    assert not list(sealed.parent.glob("sealed.*"))


def test_a_sealed_aggregate_keeps_the_strategy_state_after_and_before_its_round(
    tmp_path: Path,
) -> None:
    from fedserver.upstream import SiteAggregate, SiteFiles

    files = SiteFiles(tmp_path)
    files.root.mkdir(parents=True)
    model = make_model(1)
    after = {"opt.m.0": np.full(3, 0.5, np.float32)}
    before = {"opt.m.0": np.zeros(3, np.float32)}
    agg = SiteAggregate(
        update_id="site-1",
        base_version=4,
        round=5,
        num_samples=60,
        applied=("u1",),
        missed=(),
        arrays=model,
        state=after,
        state_before=before,
    )
    # a stateful strategy: both states read back
    files.save(agg)
    got = files.load()
    assert got is not None and got.state is not None and got.state_before is not None
    np.testing.assert_array_equal(got.state["opt.m.0"], after["opt.m.0"])
    np.testing.assert_array_equal(got.state_before["opt.m.0"], before["opt.m.0"])
    # a stateless one: no state files, and empty (known) states
    files.save(replace(agg, state={}, state_before={}))
    got = files.load()
    assert got is not None and got.state == {} and got.state_before == {}
    assert sorted(p.name for p in files.root.iterdir()) == ["sealed.fedrlt", "sealed.json"]
    # a record sealed before the states were kept: not known (the site keeps what it has)
    record = files.root / "sealed.json"
    old = {k: v for k, v in json.loads(record.read_text()).items() if k != "states"}
    record.write_text(json.dumps(old))
    got = files.load()
    assert got is not None and got.state is None and got.state_before is None
    files.clear()
    assert list(files.root.iterdir()) == []


async def test_a_site_whose_aggregate_the_upstream_did_not_count_returns_to_its_state_before(
    tmp_path: Path,
) -> None:
    """Site A (server momentum) is down when the global round closes without it, then seals
    its round on the old version while the global server is down too: once back, the global
    server refuses the aggregate as stale, and the version A commits next carries A's strategy
    state from before that round, not the step its dropped round took."""
    # Prepare: a global server closing its rounds at a deadline; sites A and B serve version 0
    initial = make_model(0)
    top, global_cfg = await restartable_global(tmp_path / "global", initial, round_deadline=0.5)
    momentum = {"strategy": "fedavgm", "strategy_params": {"weighted": True}}
    a_cfg = replace(site_config(tmp_path / "site-a", top, "site-a", **momentum), min_clients=1)
    b_cfg = replace(site_config(tmp_path / "site-b", top, "site-b"), min_clients=1)
    a, b = LiveServer(a_cfg), LiveServer(b_cfg)
    await a.start()
    await b.start()
    sealed = tmp_path / "site-a" / "upstream" / "sealed.json"
    try:
        for site, r in ((a, "a1"), (b, "b1")):
            async with site.client(r) as c:
                await c.join()
                await c.wait_for_model(-1, timeout=30)
        # Execute: A stops; the global round closes at its deadline with B alone
        await a.stop()
        async with b.client("b1") as c:
            await robot_round(c, -1, 1)
        await _until(lambda: top.store.latest_version() == 1, "the global round to close")
        await top.stop()
        # A comes back while the global server is down, and seals its round on version 0
        a = LiveServer(a_cfg)
        await a.start()
        async with a.client("a1") as c:
            await c.join()
            await robot_round(c, -1, 1)
        await _until(sealed.exists, "site A to seal its round")
        sealed_state = a.coordinator.strategy.state_dict()
        top, committed, in_memory = await _global_back(global_cfg, a)
    finally:
        await a.stop()
        await b.stop()
        await top.stop()
    # Assert: the sealed round had taken a momentum step; version 1 carries none of it
    assert sealed_state and any(np.any(v != 0) for v in sealed_state.values())
    assert committed == {} and in_memory == {}
