"""Client sampling over real gRPC on 127.0.0.1: cohorts of K robots per round, robots left out
waiting (not dropped), availability from join capabilities, and restarts."""

from __future__ import annotations

import asyncio
import logging
import sqlite3
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model

from fedclient.client import FederationClient, GlobalModel, LeftOut, StaleUpdateError
from fedserver.sampling import select

pytestmark = pytest.mark.asyncio


def _shifted(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


async def _robot(client: FederationClient, offset: float) -> list[int]:
    """A light robot: for each version, train (shift the weights) and push if its status
    says it is selected, else wait for the next version; returns the rounds it trained."""
    trained: list[int] = []
    version = -1
    while True:
        model = await client.wait_for_model(version, timeout=30)
        if model.run_complete:
            return trained
        status = await client.status()
        if status.global_version == model.version and not status.not_selected:
            await client.push(
                _shifted(model.weights, offset), base_version=model.version, num_samples=1
            )
            trained.append(model.round)
        version = model.version


def _aggregated(state_dir: Path) -> dict[int, set[str]]:
    """Version -> the clients whose updates the server folded into it (its store)."""
    db = sqlite3.connect(state_dir / "state.db")
    try:
        rows = db.execute(
            "SELECT applied_version, client_id FROM updates WHERE applied_version > 0"
        ).fetchall()
    finally:
        db.close()
    out: dict[int, set[str]] = defaultdict(set)
    for version, client in rows:
        out[version].add(client)
    return dict(out)


@pytest.mark.parametrize("strategy", ["fedavg", "fedprox", "median"])
async def test_each_round_aggregates_the_k_sampled_robots_and_the_others_wait(
    server_factory: Any, tmp_path: Path, strategy: str
) -> None:
    # Prepare: 5 available robots and a docked one, 2 sampled per round, 6 rounds
    seed, rounds = 3, 6
    names = [f"robot-{i}" for i in range(5)]
    async with server_factory(
        rounds=rounds,
        min_clients=1,
        sample=2,
        sample_seed=seed,
        round_deadline=600,
        strategy=strategy,
    ) as srv:
        robots = [srv.client(n, capabilities={"battery": "0.9", "bridge": "sim"}) for n in names]
        docked = srv.client("robot-docked", capabilities={"docked": "true", "battery": "0.5"})
        for c in [*robots, docked]:
            await c.join()
        await srv.publish_initial(make_model(0))
        docked_status = await docked.status()
        # Execute
        trained = await asyncio.wait_for(
            asyncio.gather(*(_robot(c, 1.0) for c in robots)), timeout=60
        )
        final = await robots[0].wait_for_model(rounds - 1, timeout=10)
        statuses = [await c.status() for c in [*robots, docked]]
        for c in [*robots, docked]:
            await c.leave("done")
            await c.close()
    aggregated = _aggregated(tmp_path / "state")
    # Assert: every round aggregated exactly 2 updates, those of the robots the seeded draw
    # picks for it (never the docked robot)
    assert final.version == rounds and final.run_complete
    expected = {r: set(select(names, 2, seed=seed, round_number=r)) for r in range(1, rounds + 1)}
    assert aggregated == expected
    assert all(len(v) == 2 for v in aggregated.values())
    by_robot = {n: [r for r in range(1, rounds + 1) if n in expected[r]] for n in names}
    assert dict(zip(names, trained, strict=True)) == by_robot
    # the robots left out of a round stayed registered and took part in later ones
    left_out_then_picked = [
        n
        for n in names
        if any(r not in by_robot[n] and r < max(by_robot[n], default=0) for r in range(1, rounds))
    ]
    assert left_out_then_picked
    assert docked_status.not_selected and docked_status.registered
    assert docked_status.cohort_size == 2
    assert all(s.registered and s.missed_rounds == [] for s in statuses)  # waiting is no miss


async def test_an_upload_from_outside_the_cohort_is_refused_and_not_counted(
    server_factory: Any, tmp_path: Path
) -> None:
    names = ["a", "b", "c"]
    async with server_factory(rounds=1, min_clients=1, sample=1, sample_seed=0) as srv:
        clients = {n: srv.client(n) for n in names}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(1))
        (chosen,) = select(names, 1, seed=0, round_number=1)
        outsider = next(n for n in names if n != chosen)
        base = await clients[outsider].wait_for_model(-1, timeout=10)
        # Execute: the outsider trains anyway (an old robot would) and pushes
        with pytest.raises(StaleUpdateError, match="was not selected for round 1"):
            await clients[outsider].push(_shifted(base.weights, 5.0), base_version=0, num_samples=1)
        pending = (await clients[chosen].status()).pending_updates
        await clients[chosen].push(_shifted(base.weights, 1.0), base_version=0, num_samples=1)
        final = await clients[outsider].wait_for_model(0, timeout=10)
        for c in clients.values():
            await c.close()
    # Assert: the round took the chosen robot's update alone
    assert pending == 0
    assert _aggregated(tmp_path / "state") == {1: {chosen}}
    np.testing.assert_allclose(final.weights["fc1.bias"], base.weights["fc1.bias"] + 1.0, rtol=1e-6)


async def test_a_robot_that_docks_gives_up_its_place_and_returns_when_undocked(
    server_factory: Any,
) -> None:
    # Prepare: 3 robots, 2 per round
    names = ["a", "b", "c"]
    async with server_factory(rounds=3, min_clients=1, sample=2, sample_seed=1) as srv:
        clients = {n: srv.client(n, capabilities={"battery": "0.8"}) for n in names}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(2))
        cohort = set(select(names, 2, seed=1, round_number=1))
        leaving = sorted(cohort)[0]
        (spare,) = set(names) - cohort
        spare_before = await clients[spare].status()
        # Execute: a member's battery runs low before it reports (it joins again to say so)
        clients[leaving].capabilities["battery"] = "0.1"
        await clients[leaving].join()
        after = {n: await c.status() for n, c in clients.items()}
        # round 1 closes with the two robots now in the cohort
        base = await clients[spare].wait_for_model(-1, timeout=10)
        for n in set(names) - {leaving}:
            await clients[n].push(_shifted(base.weights, 1.0), base_version=0, num_samples=1)
        v1 = await clients[leaving].wait_for_model(0, timeout=10)
        round2 = {n: (await c.status()).not_selected for n, c in clients.items()}
        # recharged: it may be sampled again from the next round on
        clients[leaving].capabilities["battery"] = "0.95"
        await clients[leaving].join()
        round2_after = {n: (await c.status()).not_selected for n, c in clients.items()}
        for c in clients.values():
            await c.close()
    # Assert
    assert spare_before.not_selected
    assert after[leaving].not_selected and not after[spare].not_selected
    assert v1.version == 1
    assert round2[leaving] and not any(v for n, v in round2.items() if n != leaving)
    assert round2_after == round2  # the open round's cohort was full: nobody displaced


async def test_a_restart_keeps_the_open_rounds_cohort(server_factory: Any) -> None:
    # Prepare: round 1 opens with a, b, c available; d joins later. A fresh draw among all
    # four would pick d (the seed is chosen so): the stored cohort must win.
    seed = next(s for s in range(1000) if "d" in select("abcd", 2, seed=s, round_number=1))
    config = {"rounds": 2, "min_clients": 1, "sample": 2, "sample_seed": seed}
    async with server_factory(**config) as srv:
        for n in "abc":
            async with srv.client(n) as c:
                await c.join()
        await srv.publish_initial(make_model(3))
        async with srv.client("d") as d:
            await d.join()
        before = {n: srv.coordinator.status(n).not_selected for n in "abcd"}
    # Execute
    async with server_factory(**config) as srv:
        after = {n: srv.coordinator.status(n).not_selected for n in "abcd"}
        chosen = [n for n in "abcd" if not after[n]]
        async with srv.client(chosen[0]) as c:
            base = await c.wait_for_model(-1, timeout=10)
            await c.push(_shifted(base.weights, 1.0), base_version=0, num_samples=1)
            status = await c.status()
    # Assert
    assert before == after
    assert set(chosen) == set(select("abc", 2, seed=seed, round_number=1)) and before["d"]
    assert status.reported_this_round and status.global_version == 0  # waits for the other


async def test_a_fedserver_process_keeps_its_cohort_across_sigkill(
    server_process: Any, tmp_path: Path
) -> None:
    # Prepare: `fedserver --sample 2`; round 1 opens with a, b, c, then d joins (a fresh draw
    # among all four would pick d: the seed is chosen so); one member reports
    seed = next(s for s in range(1000) if "d" in select("abcd", 2, seed=s, round_number=1))
    proc = server_process(
        ["--listen", "127.0.0.1:0", "--state-dir", str(tmp_path / "state"), "--rounds", "2",
         "--min-clients", "1", "--sample", "2", "--sample-seed", str(seed)]
    )  # fmt: skip
    proc.start()
    early = {n: proc.client(n) for n in "abc"}
    for c in early.values():
        await c.join()
    await proc.publish_initial(make_model(4))
    late = proc.client("d")
    await late.join()
    before = {n: (await c.status()).not_selected for n, c in {**early, "d": late}.items()}
    first, second = (n for n in "abcd" if not before[n])
    base = await early[first].wait_for_model(-1, timeout=20)
    await early[first].push(_shifted(base.weights, 1.0), base_version=0, num_samples=1)
    for c in [*early.values(), late]:
        await c.close()
    # Execute: kill -9 mid-round, restart on the same state
    proc.kill()
    proc.start()
    robots = {n: proc.client(n) for n in "abcd"}
    after = {n: (await c.status()).not_selected for n, c in robots.items()}
    await robots[second].push(_shifted(base.weights, 1.0), base_version=0, num_samples=1)
    v1 = await robots[first].wait_for_model(0, timeout=20)
    round2 = {n: (await c.status()).not_selected for n, c in robots.items()}
    for c in robots.values():
        await c.close()
    proc.kill()
    # Assert: the restarted server kept round 1's cohort (without d), closed it with its two
    # members, and drew round 2 among all four
    assert after == before and before["d"]
    assert {first, second} == set(select("abc", 2, seed=seed, round_number=1))
    assert v1.version == 1
    assert {n for n in "abcd" if not round2[n]} == set(select("abcd", 2, seed=seed, round_number=2))
    assert _aggregated(tmp_path / "state") == {1: {first, second}}
    assert "event=cohort_restored round=1" in (tmp_path / "server.log").read_text()


async def test_a_robot_left_out_is_told_of_the_version_without_its_weights(
    server_factory: Any,
) -> None:
    # Prepare: 2 robots, 1 per round, 2 rounds
    async with server_factory(rounds=2, min_clients=1, sample=1, round_deadline=600) as srv:
        robots = {n: srv.client(n) for n in ("a", "b")}
        for c in robots.values():
            await c.join()
        await srv.publish_initial(make_model(0))
        answers: list[dict[str, Any]] = []
        # Execute: each version, both ask for its weights only if its round selected them;
        # the one selected trains on it
        for after in (-1, 0, 1):
            got = {n: await c.pull_if_selected(after, wait=5) for n, c in robots.items()}
            answers.append(got)
            for c in robots.values():
                model = got[c.client_id]
                if isinstance(model, GlobalModel) and not model.run_complete:
                    await c.push(_shifted(model.weights, 1.0), base_version=model.version,
                                 num_samples=1)  # fmt: skip
        for c in robots.values():
            await c.close()
    # Assert: versions 0 and 1 went to exactly one robot each, the other was told the
    # version and got no weights; the final model (version 2) went to both
    for version, got in enumerate(answers[:2]):
        kinds = sorted(type(a).__name__ for a in got.values())
        assert kinds == ["GlobalModel", "LeftOut"], got
        assert all(a.version == version for a in got.values() if isinstance(a, LeftOut))
    final = answers[2]
    assert all(isinstance(a, GlobalModel) and a.run_complete and a.version == 2
               for a in final.values())  # fmt: skip


# -- liveness: a sampled round always has robots enough to close ------------------------------
async def test_a_fraction_takes_at_least_min_clients_robots(server_factory: Any) -> None:
    # Prepare: 0.3 of 3 robots is 1, but a round needs min_clients = 2 updates to close
    names = ["a", "b", "c"]
    async with server_factory(rounds=1, min_clients=2, sample=0.3, round_deadline=600) as srv:
        clients = {n: srv.client(n) for n in names}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(1))
        chosen = select(names, 2, seed=0, round_number=1)
        left_out = await clients[next(n for n in names if n not in chosen)].status()
        # Execute: the two robots the draw ranks first report
        for i, n in enumerate(chosen):
            await clients[n].push(_shifted(make_model(1), float(i)), base_version=0, num_samples=1)
        final = await clients[chosen[0]].wait_for_model(0, timeout=10)
        for c in clients.values():
            await c.close()
    # Assert: the cohort was the floor (2, in draw order) and the round closed with them
    assert left_out.cohort_size == 2 and left_out.not_selected
    assert final.version == 1


async def test_a_fraction_takes_as_many_robots_as_the_rule_needs(server_factory: Any) -> None:
    # Prepare: Krum with f = 1 aggregates 5 updates or more; 0.5 of 6 robots would be 3
    names = [f"r{i}" for i in range(6)]
    async with server_factory(
        rounds=1,
        min_clients=1,
        sample=0.5,
        round_deadline=600,
        strategy="krum",
        strategy_params={"f": 1},
    ) as srv:
        clients = {n: srv.client(n) for n in names}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(1))
        cohort = select(names, 5, seed=0, round_number=1)
        size = (await clients[cohort[0]].status()).cohort_size
        # Execute
        for i, n in enumerate(cohort):
            await clients[n].push(_shifted(make_model(1), 0.1 * i), base_version=0, num_samples=1)
        final = await clients[cohort[0]].wait_for_model(0, timeout=10)
        for c in clients.values():
            await c.close()
    # Assert: five robots were sampled, and Krum could choose among their updates
    assert size == 5
    assert final.version == 1


async def test_a_member_that_never_reports_cannot_hold_the_round_past_its_deadline(
    server_factory: Any, caplog: pytest.LogCaptureFixture
) -> None:
    # Prepare: 2 of 4 robots per round, both needed; one member stays connected (it polls
    # its status, as a robot that refused the model does) but never uploads
    names = ["a", "b", "c", "d"]
    async with server_factory(rounds=1, min_clients=2, sample=2, round_deadline=1.0) as srv:
        clients = {n: srv.client(n) for n in names}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(1))
        first, silent = select(names, 2, seed=0, round_number=1)
        spare = select(set(names) - {first, silent}, 1, seed=0, round_number=1)[0]
        await clients[first].push(_shifted(make_model(1), 1.0), base_version=0, num_samples=1)
        before = await clients[spare].status()
        # Execute: wait (bounded) for the spare to be selected once the deadline passed
        loop = asyncio.get_running_loop()
        start = loop.time()
        with caplog.at_level(logging.WARNING, logger="fedserver"):
            while (await clients[spare].status()).not_selected and loop.time() - start < 10:
                await clients[silent].status()
                await asyncio.sleep(0.2)
            waited = loop.time() - start
            await clients[spare].push(_shifted(make_model(1), 2.0), base_version=0, num_samples=1)
            final = await clients[first].wait_for_model(0, timeout=10)
        for c in clients.values():
            await c.close()
    # Assert: the spare (next in key order) was added after the deadline, and its update
    # closed the round; the silent member kept its place but did not hold the round
    grown = [r for r in caplog.records if r.getMessage() == "cohort_grown"]
    assert before.not_selected and waited < 5
    assert final.version == 1
    assert len(grown) == 1 and grown[0].__dict__["fedrl_fields"]["added"] == spare


async def test_a_member_docking_closes_a_round_the_others_completed(server_factory: Any) -> None:
    # Prepare: 2 of robots a, b per round; a reports, then b docks before reporting
    async with server_factory(rounds=1, min_clients=1, sample=2, round_deadline=600) as srv:
        clients = {n: srv.client(n) for n in ("a", "b")}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(1))
        await clients["a"].push(_shifted(make_model(1), 1.0), base_version=0, num_samples=1)
        # Execute
        await clients["b"].report({"docked": "true"})
        final = await clients["a"].wait_for_model(0, timeout=10)
        for c in clients.values():
            await c.close()
    # Assert: the round closed with a's update when b docked, not at its 600 s deadline
    assert final.version == 1


async def test_a_robot_a_freed_place_takes_in_is_sent_the_version_at_once(
    server_factory: Any,
) -> None:
    # Prepare: 1 of a, b, c per round; the draw picks a. b and c are left out and wait in
    # long-polls of 60 s for a version whose round selects them; a member waits for version 1
    seed = next(s for s in range(1000) if select("abc", 1, seed=s, round_number=1) == ["a"])
    async with server_factory(rounds=1, min_clients=1, sample=1, sample_seed=seed) as srv:
        clients = {n: srv.client(n) for n in "abc"}
        for c in clients.values():
            await c.join()
        await srv.publish_initial(make_model(0))
        told = {n: await clients[n].pull_if_selected(-1) for n in "bc"}
        waits = {n: asyncio.create_task(clients[n].pull_if_selected(0, wait=60)) for n in "bc"}
        member = asyncio.create_task(clients["a"].pull_if_selected(0, wait=60))
        for _ in range(100):  # until b's and c's long-polls wait on the server (bounded: 10 s)
            if sum(len(w) for w in getattr(srv.coordinator, "_selection_waits", {}).values()) == 2:
                break
            await asyncio.sleep(0.1)
        # Execute: a docks before reporting; its place goes to the next of the draw
        await clients["a"].report({"docked": "true"})
        done, _ = await asyncio.wait(set(waits.values()), timeout=10)
        status = {n: await clients[n].status() for n in "bc"}
        await asyncio.sleep(0.5)
        still = {n: not t.done() for n, t in waits.items()}
        member_waits = not member.done()
        (taken,) = [n for n in "bc" if not status[n].not_selected]
        chosen = waits[taken].result() if waits[taken].done() else None
        for task in [*waits.values(), member]:
            task.cancel()
        await asyncio.gather(*waits.values(), member, return_exceptions=True)
        for c in clients.values():
            await c.close()
    # Assert: the robot taken in got version 0's weights within seconds, not after its 60 s;
    # the one still left out, and the member waiting for the next version, still waited
    assert all(isinstance(t, LeftOut) and t.version == 0 for t in told.values()), told
    assert len(done) == 1
    assert isinstance(chosen, GlobalModel) and chosen.version == 0 and not chosen.run_complete
    for name, array in make_model(0).items():
        np.testing.assert_array_equal(chosen.weights[name], array)
    (other,) = set("bc") - {taken}
    assert status[other].not_selected and still[other]
    assert member_waits
