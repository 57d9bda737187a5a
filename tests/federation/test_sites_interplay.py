"""Sites (``fedserver --upstream``) with what surrounds them: limits, robust and asynchronous
strategies, the norm bound, deadlines and client sampling.

Real gRPC on 127.0.0.1: a global server and site servers in-process, light robots that send
fixed updates with fixed sample counts. Each test is a defect an outside review reproduced
(the review's finding number is in the test's docstring).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import LiveServer, Model, make_model
from live_server import running, until

from fedclient.client import FederationClient, GlobalModel, StaleUpdateError
from fedserver.config import ServerConfig, UpstreamConfig, build_config
from fedserver.coordinator import Coordinator
from fedserver.store import StateStore
from fedserver.strategies import make_strategy
from fedserver.upstream import Upstream

WEIGHTED: dict[str, Any] = {"strategy": "fedavg", "strategy_params": {"weighted": True}}


def delta(index: int, round_: int = 1) -> Model:
    """The fixed change robot number ``index`` makes in round ``round_``."""
    seed = 1000 * round_ + index
    return {k: v * np.float32(0.5) for k, v in make_model(seed).items()}


async def one_round(client: FederationClient, index: int, samples: int) -> None:
    """Join, take the first version, push robot ``index``'s round-1 update on it."""
    async with client:
        await client.join()
        model = await client.wait_for_model(-1, timeout=60)
        weights = {k: v + delta(index)[k] for k, v in model.weights.items()}
        await client.push(weights, base_version=model.version, num_samples=samples)


def link(top: LiveServer, site: str) -> UpstreamConfig:
    return UpstreamConfig(
        address=top.target, token_file=top.token_file(site), poll=2.0, retry_max_delay=0.5
    )


def global_config(state: Path, **options: Any) -> ServerConfig:
    """The global server: one round of weighted FedAvg waiting for two sites, unless
    ``options`` say otherwise."""
    return ServerConfig(
        state_dir=state / "global",
        listen="127.0.0.1:0",
        **{"rounds": 1, "min_clients": 2, **WEIGHTED, **options},
    )


@asynccontextmanager
async def two_sites(
    state: Path, initial: Model, a: dict[str, Any], b: dict[str, Any], **options: Any
) -> AsyncIterator[tuple[LiveServer, LiveServer, LiveServer]]:
    """The global server (``global_config(state, **options)``) with ``initial`` published,
    and its sites ``site-a`` and ``site-b`` (with options ``a`` and ``b``), all started."""
    async with running(global_config(state, **options)) as top:
        await top.publish_initial(initial)
        async with (
            running(site(state, top, "site-a", **a)) as site_a,
            running(site(state, top, "site-b", **b)) as site_b,
        ):
            yield top, site_a, site_b


def site(state: Path, top: LiveServer, name: str, **options: Any) -> ServerConfig:
    """A site server of ``top`` (weighted FedAvg unless ``options`` say otherwise)."""
    return ServerConfig(
        state_dir=state / name,
        listen="127.0.0.1:0",
        upstream=link(top, name),
        **{**WEIGHTED, **options},
    )


def events(caplog: pytest.LogCaptureFixture, name: str) -> list[dict[str, Any]]:
    return [dict(getattr(r, "fedrl_fields", {})) for r in caplog.records if r.getMessage() == name]


def model_of(server: LiveServer, version: int) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, np.float64) for k, v in server.store.load_model(version).items()}


def step(initial: Model, weights: dict[str, float], deltas: dict[str, Model]) -> Model:
    """``initial`` plus the ``weights``-weighted mean of ``deltas``, in float64."""
    total = sum(weights.values())
    return {
        k: initial[k].astype(np.float64)
        + sum(w * deltas[s][k].astype(np.float64) for s, w in weights.items()) / total
        for k in initial
    }


def assert_model(got: dict[str, np.ndarray], want: Model) -> None:
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6, atol=1e-6)


# -- an asynchronous strategy at a site (finding 8) -----------------------------------------------
@pytest.mark.parametrize("strategy", ["fedasync", "fedbuff"])
def test_a_site_refuses_an_asynchronous_strategy(tmp_path: Path, strategy: str) -> None:
    """Finding 8: a site under FedAsync sealed after its first robot's update and refused its
    other robots' updates until the next global version. It is refused at configuration
    time, from flags as from code, with a message that says what to use instead."""
    flags = {"strategy": strategy, "upstream": {"address": "127.0.0.1:1"}}
    with pytest.raises(ValueError, match=r"asynchronous; a site server .* needs a synchronous"):
        build_config(None, flags)
    link_to = UpstreamConfig(address="127.0.0.1:1")
    config = ServerConfig(state_dir=tmp_path, strategy=strategy, upstream=link_to)
    store = StateStore(config.state_dir)
    try:
        coordinator = Coordinator(config, make_strategy(strategy, {}), store)
        with pytest.raises(ValueError, match=r"The upstream .* may run an asynchronous"):
            Upstream(link_to, config.state_dir).attach(coordinator)
    finally:
        store.close()
    # (the same strategy without an upstream, and a synchronous one at a site, are fine)
    assert build_config(None, {"strategy": strategy}).upstream is None
    assert build_config(None, {**flags, "strategy": "median"}).upstream is not None


# -- the upstream's max_num_samples (finding 1) ----------------------------------------------
async def test_a_site_whose_samples_exceed_the_upstreams_cap_is_clamped_not_shut_out(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Finding 1: two robots within their site's cap (600,000 samples each, cap 10^6 at both
    levels) summed past the global server's cap; the global refused the site's aggregate at
    every resend and its round, waiting for both sites, never closed. The global announces
    its cap at join and the site sends at most that (logged), so the round closes with the
    site weighing exactly the cap."""
    # Prepare: a global server waiting for 2 sites; site A's two robots claim 600,000 each
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    async with two_sites(tmp_path, initial, {"min_clients": 2}, {"min_clients": 1}) as servers:
        top, a, b = servers
        # Execute
        await asyncio.gather(
            one_round(a.client("a1"), 0, 600_000),
            one_round(a.client("a2"), 1, 600_000),
            one_round(b.client("b1"), 2, 10),
        )
        await until(lambda: top.store.latest_version() == 1, "the global round to close")
        v1 = model_of(top, 1)
    # Assert: site A weighed the global cap, 10^6 (its robots' mean delta), site B 10
    a_step = {k: (delta(0)[k] + delta(1)[k]) / 2 for k in initial}
    assert_model(v1, step(initial, {"a": 1_000_000, "b": 10}, {"a": a_step, "b": delta(2)}))
    clamped = events(caplog, "site_samples_clamped")
    assert [(e["samples"], e["sent"]) for e in clamped] == [(1_200_000, 1_000_000)]
    assert events(caplog, "site_aggregate_refused") == []
    joined = events(caplog, "upstream_joined")
    assert {e["max_num_samples"] for e in joined} == {1_000_000}


# -- a robust rule at a site (finding 2) ----------------------------------------------------------
async def test_a_robust_site_does_not_forward_a_discarded_robots_sample_claim(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Finding 2: site A's median kept a Byzantine robot's delta (+100 everywhere) out of the
    site's aggregate, but the site still reported the sum of all claims, the attacker's
    999,000 included: site A outweighed site B 33,000 to 1 and B's robots were erased from
    the global model. Under a rule that does not weigh by samples each robot now counts for
    at most the round's lower median claim, so site A weighs 3 x 10, as site B does."""
    # Prepare: site A (median) has two honest robots and the attacker, site B (weighted FedAvg)
    # three honest robots, all honest ones claiming 10 samples; no norm bound anywhere
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    unbounded: dict[str, Any] = {"min_clients": 3, "norm_bound": 0.0}
    robust = {"strategy": "median", "strategy_params": {}, **unbounded}
    async with two_sites(tmp_path, initial, robust, unbounded, norm_bound=0.0) as (top, a, b):

        async def byzantine() -> None:
            async with a.client("evil") as c:
                await c.join()
                m = await c.wait_for_model(-1, timeout=30)
                attack = np.float32(100)  # on every weight: the median discards it
                w = {k: np.asarray(v, np.float32) + attack for k, v in m.weights.items()}
                await c.push(w, base_version=m.version, num_samples=999_000)

        # Execute
        await asyncio.gather(
            one_round(a.client("a1"), 0, 10), one_round(a.client("a2"), 1, 10), byzantine(),
            *(one_round(b.client(f"b{i}"), 2 + i, 10) for i in range(3)),
        )  # fmt: skip
        await until(lambda: top.store.latest_version() == 1, "the global round to close")
        v1 = model_of(top, 1)
    # Assert: both sites weighed 30; A's step is the median of its three (the attacker's +100
    # is the largest everywhere: the larger of the honest two), B's the mean of its three
    sent = events(caplog, "site_aggregate_sent")
    assert sorted(e["samples"] for e in sent) == [30, 30]
    assert sorted(e["claimed"] for e in events(caplog, "site_round_closed")) == [30, 999_020]
    a_step = {k: np.maximum(delta(0)[k], delta(1)[k]) for k in initial}
    b_step = {k: np.mean([delta(2 + i)[k] for i in range(3)], axis=0) for k in initial}
    assert_model(v1, step(initial, {"a": 30, "b": 30}, {"a": a_step, "b": b_step}))


# -- the global server's adaptive norm bound (finding 4) ------------------------------------------
async def test_sites_of_different_sizes_give_the_flat_model_with_the_default_norm_bound(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Finding 4: the global server's default bound (3 x the lower median norm) cut site A's
    aggregate (one robot) down against site B's (the mean of 12 robots: ~1/sqrt(12) as long),
    so two sites were not the flat server of their 13 robots. Site aggregates no longer set
    the bound, and at a global server of sites only nothing is bounded adaptively."""
    # Prepare: the flat reference, one server of all 13 robots (defaults: norm_bound 3)
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    robots = {"a1": "site-a"} | {f"b{i}": "site-b" for i in range(1, 13)}
    flat_cfg = ServerConfig(
        state_dir=tmp_path / "flat", listen="127.0.0.1:0", rounds=1, min_clients=13, **WEIGHTED
    )
    async with running(flat_cfg) as flat:
        await flat.publish_initial(initial)
        await asyncio.gather(*(one_round(flat.client(r), i, 10) for i, r in enumerate(robots)))
        await until(lambda: flat.store.latest_version() == 1, "the flat round")
        flat_v1 = model_of(flat, 1)
    # Execute: the same robots at two sites (1 and 12 robots), every bound at its default
    async with two_sites(tmp_path, initial, {"min_clients": 1}, {"min_clients": 12}) as servers:
        top, a, b = servers
        at = {"site-a": a, "site-b": b}
        await asyncio.gather(
            *(one_round(at[s].client(r), i, 10) for i, (r, s) in enumerate(robots.items()))
        )
        await until(lambda: top.store.latest_version() == 1, "the global round", 60)
        top_v1 = model_of(top, 1)
    # Assert: the flat model, to float precision; nothing was bounded
    assert_model(top_v1, flat_v1)
    assert events(caplog, "update_bounded") == []


async def test_a_robot_claiming_to_be_a_site_is_still_bounded_by_the_robots_norms(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The other side of finding 4's fix: ``kind=site`` is a capability the client sends, so
    it must not buy a way round the bound. At a global server with robots, a client that
    joins as a site is bounded against the robots' norms like any robot (it only loses its
    own say in the bound): its 1000-fold delta is cut to 3 x the robots' lower median."""
    # Prepare: three honest robots and a "site" that is a robot sending its delta x 1000
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    cfg = global_config(tmp_path, min_clients=4)
    async with running(cfg) as top:
        await top.publish_initial(initial)

        async def fake_site() -> None:
            async with top.client("fake-site", capabilities={"kind": "site"}) as c:
                await c.join()
                m = await c.wait_for_model(-1, timeout=30)
                big = {
                    k: np.asarray(v, np.float32) + np.float32(1000) * delta(3)[k]
                    for k, v in m.weights.items()
                }
                await c.push(big, base_version=m.version, num_samples=10)

        # Execute
        await asyncio.gather(
            *(one_round(top.client(f"r{i}"), i, 10) for i in range(3)), fake_site()
        )
        await until(lambda: top.store.latest_version() == 1, "the round")
    # Assert: the fake site (only) was bounded, at 3 x the lower median of the robots' norms
    norms = sorted(
        float(np.sqrt(sum(np.sum(np.square(delta(i)[k], dtype=np.float64)) for k in initial)))
        for i in range(3)
    )
    bounded = events(caplog, "update_bounded")
    assert [e["client"] for e in bounded] == ["fake-site"]
    assert float(bounded[0]["bound"]) == pytest.approx(3 * norms[1], rel=1e-4)


# -- deadlines (finding 5) ----------------------------------------------------------------------
async def test_a_site_closes_its_round_in_time_for_the_upstreams_deadline(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Finding 5: with the same round deadline at site and global (here 8 s), site A's round,
    which opens when A adopts the version (after the global's round opened), closed after the
    global's had, so one silent robot at A dropped A's reporting robot too. A site now closes
    its round no later than the upstream's deadline less a margin (GetStatus tells it)."""
    # Prepare: global and sites close rounds 8 s after they open; site A has a robot that
    # joins and never reports, site B one robot. (The global's round opens at the initial
    # publish, before the sites and robots are up: under load 2 s left A no time to upload.)
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    deadline = 8.0
    options = {"min_clients": 1, "round_deadline": deadline}
    async with two_sites(tmp_path, initial, options, options, **options) as (top, a, b):
        async with a.client("a-silent") as silent:
            await silent.join()
            # Execute
            await asyncio.gather(one_round(a.client("a1"), 0, 10), one_round(b.client("b1"), 1, 10))
            await until(lambda: top.store.latest_version() == 1, "the global round")
            await until(lambda: a.store.latest_version() == 1, "site A to adopt version 1")
        v1 = model_of(top, 1)
    # Assert: version 1 is the mean of both sites' robots; A's robot's update was applied
    assert_model(v1, step(initial, {"a1": 10, "b1": 10}, {"a1": delta(0), "b1": delta(1)}))
    adopted = [e for e in events(caplog, "upstream_version") if e["version"] == 1]
    assert {(e["applied"], e["dropped"]) for e in adopted} == {(1, 0)}
    capped = [e for e in events(caplog, "upstream_round") if e["version"] == 0]
    assert capped and all(e["selected"] and 0 < e["closes_in"] < deadline for e in capped)


# -- a sampling global server (finding 9) -------------------------------------------------------
async def _selected(client: FederationClient, selected: bool, timeout: float = 20.0) -> None:
    for _ in range(int(timeout / 0.1)):
        if (await client.status()).not_selected != selected:
            return
        await asyncio.sleep(0.1)
    raise AssertionError(f"{client.client_id} was never told selected={selected}")


async def test_a_site_left_out_by_a_sampling_global_tells_its_robots_and_waits(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Finding 9: a site the global server's sampling (--sample 1) left out never asked, so
    its robots trained the round, and the global refused the aggregate ("not selected"): all
    that work was dropped every such round. The site now asks before serving a version, tells
    its robots not_selected and takes no update; when a place is refilled with it (here the
    selected site is removed by the operator) it notices, ends its robots' long-polls with the
    version, and they train."""
    # Prepare: the global server samples one of its two sites per round
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    cfg = global_config(tmp_path, min_clients=1, sample=1, sample_seed=1)
    async with (
        running(cfg) as top,
        running(site(tmp_path, top, "site-a", min_clients=1)) as a,
        running(site(tmp_path, top, "site-b", min_clients=1)) as b,
    ):
        await until(lambda: top.coordinator.status().registered_clients == 2, "both sites")
        await top.publish_initial(initial)
        chosen = "site-b" if top.coordinator.status("site-a").not_selected else "site-a"
        left = b if chosen == "site-a" else a
        async with left.client("r1") as robot:
            # Execute: the left-out site's robot asks, and pushes all the same
            await robot.join()
            model = await robot.wait_for_model(-1, timeout=30)
            told = (await robot.status()).not_selected
            weights = {k: v + delta(0)[k] for k, v in model.weights.items()}
            # (bounded: a push accepted by a left-out site long-polls for a version that the
            # upstream, refusing the site's aggregate, is slow to make)
            with pytest.raises(StaleUpdateError, match="not selected by its upstream"):
                await asyncio.wait_for(robot.push(weights, base_version=0, num_samples=10), 20)
            # the operator removes the chosen site: its place goes to the left-out one, and
            # the robot's long-poll for a version that selects it ends with version 0
            waiting = asyncio.create_task(robot.pull_if_selected(0, wait=60))
            await asyncio.sleep(0.5)  # (the long-poll is on the site)
            await top.coordinator.leave(chosen, "operator")
            taken_in = await asyncio.wait_for(waiting, 20)
            await _selected(robot, True)
            await asyncio.wait_for(robot.push(weights, base_version=0, num_samples=10), 30)
            await until(lambda: top.store.latest_version() == 1, "the global round")
            await until(lambda: left.store.latest_version() == 1, "the site to adopt v1")
        v1 = model_of(top, 1)
    # Assert: told to wait, then sent version 0 once taken in, then counted: version 1 is
    # its robot's update
    assert told
    assert isinstance(taken_in, GlobalModel) and taken_in.version == 0
    assert_model(v1, step(initial, {"r1": 10}, {"r1": delta(0)}))
    adopted = [e for e in events(caplog, "upstream_version") if e["version"] == 1]
    assert sum(e["dropped"] for e in adopted) == 0 and sum(e["applied"] for e in adopted) == 1
    assert events(caplog, "site_aggregate_refused") == []


# -- a FedBuff global server of fewer sites than its buffer (finding 10) -------------------------
@pytest.mark.parametrize("buffer_size", [10, 2])
async def test_a_fedbuff_global_warns_when_its_sites_cannot_fill_its_buffer(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, buffer_size: int
) -> None:
    """Finding 10: each site sends one aggregate per global version, so a FedBuff global
    server with its default buffer of 10 and two sites never published, and said nothing.
    It now warns (``async_buffer_unreachable``) once every active client has an update
    pending; with a buffer of at most the number of sites it publishes, and does not warn."""
    # Prepare: a FedBuff global server of two sites, one robot each
    caplog.set_level(logging.INFO, logger="fedserver")
    initial = make_model(0)
    fedbuff = {"strategy": "fedbuff", "strategy_params": {"buffer_size": buffer_size}}
    one = {"min_clients": 1}
    async with two_sites(tmp_path, initial, one, one, **fedbuff) as (top, a, b):
        # Execute
        await asyncio.gather(one_round(a.client("a1"), 0, 10), one_round(b.client("b1"), 1, 10))
        if buffer_size == 2:
            await until(lambda: top.store.latest_version() == 1, "the buffer to fill")
        else:
            await until(lambda: events(caplog, "async_buffer_unreachable"), "the warning")
        version = top.coordinator.version
    # Assert
    warned = events(caplog, "async_buffer_unreachable")
    if buffer_size == 2:
        assert version == 1 and warned == []
    else:
        assert version == 0
        assert [(e["pending"], e["buffer_size"], e["active_clients"]) for e in warned] == [
            (2, 10, 2)
        ]
