"""Streaming aggregation: the mean rule folded into a running sum as updates arrive
(``fedserver.strategies.streaming``) gives the batch rule's result, holding no update."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model
from live_server import LiveServer

from fedserver import coordinator
from fedserver.config import ServerConfig
from fedserver.strategies import ClientUpdate, RunningMean, make_strategy
from fedserver.strategies.aggregate import fedavg


def _trained(base: Model, seed: int, scale: float) -> Model:
    rng = np.random.default_rng(seed)
    return {
        k: v + (rng.standard_normal(v.shape) * scale).astype(np.float32) for k, v in base.items()
    }


def test_running_mean_with_corrections_is_the_weighted_mean_of_scaled_deltas() -> None:
    # Prepare: 5 updates of a 3-tensor model, sample weights, one delta to scale by 0.25
    base = [np.asarray(a) for a in make_model(1).values()]
    updates = [
        [np.asarray(a) for a in _trained(make_model(1), i, i + 1.0).values()] for i in range(5)
    ]
    samples = [3.0, 1.0, 4.0, 1.0, 5.0]
    deltas = [[w - b for w, b in zip(u, base, strict=True)] for u in updates]
    deltas[2] = [d * np.float32(0.25) for d in deltas[2]]
    # Execute: fold each, correct the third at the end
    stream = RunningMean(base)
    for i, (u, n) in enumerate(zip(updates, samples, strict=True)):
        stream.fold(f"u{i}", u, base, n, n)
    got = stream.mean([(updates[2], base, samples[2] * (0.25 - 1.0))])
    # Assert: the batch rule's weighted mean, to float32 rounding; the sum itself unchanged
    expected = fedavg(deltas, samples)
    for g, e in zip(got, expected, strict=True):
        assert g.dtype == e.dtype and g.shape == e.shape
        np.testing.assert_allclose(g, e, rtol=1e-6, atol=1e-6)
    again = stream.mean()
    assert not np.allclose(again[0], got[0])
    with pytest.raises(ValueError, match="already folded"):
        stream.fold("u0", updates[0], base, 1.0, 1.0)


async def _fedavg_run(tmp_path: Path, streaming: bool) -> tuple[list[Model], Any]:
    """Two weighted FedAvg rounds of 4 robots (one update far longer than the others, so the
    norm bound scales it) with a server restart in the middle of round 2."""
    config = ServerConfig(
        state_dir=tmp_path / ("stream" if streaming else "batch"),
        listen="127.0.0.1:0",
        rounds=2,
        min_clients=4,
        strategy_params={"aggregator": "mean", "weighted": "true"},
    )
    versions: list[Model] = []
    srv = LiveServer(config)
    srv.coordinator._streaming = streaming
    await srv.start()
    robots = [srv.client(f"r{i}") for i in range(4)]
    for r in robots:
        await r.join()
    initial = make_model(11)
    await srv.publish_initial(initial)
    for i, r in enumerate(robots):
        update = _trained(initial, i, 20.0 if i == 3 else 0.1 * (i + 1))
        await r.push(update, base_version=0, num_samples=10 * (i + 1))
    versions.append((await robots[0].wait_for_model(0, timeout=10)).weights)
    for i, r in enumerate(robots[:2]):
        await r.push(_trained(versions[0], 10 + i, 0.2), base_version=1, num_samples=7 + i)
    memory = srv.coordinator._pending_bytes
    for r in robots:
        await r.close()
    await srv.stop()  # a restart in mid-round: the running sum is rebuilt from the files
    srv = LiveServer(config)
    srv.coordinator._streaming = streaming
    await srv.start()
    robots = [srv.client(f"r{i}") for i in range(4)]
    try:
        for i, r in enumerate(robots[2:]):
            await r.push(_trained(versions[0], 20 + i, 0.3), base_version=1, num_samples=3 + i)
        versions.append((await robots[0].wait_for_model(1, timeout=10)).weights)
    finally:
        for r in robots:
            await r.close()
        await srv.stop()
    return versions, memory


def test_tensors_of_many_blocks_fold_to_the_exact_float64_sum() -> None:
    # Prepare: a tensor of several fold blocks and a ragged tail, and a small one after it
    from fedserver.strategies.streaming import _STEP

    rng = np.random.default_rng(7)
    base = [rng.standard_normal(3 * _STEP + 5, dtype=np.float32), np.ones(3, np.float32)]
    updates = [[b + rng.standard_normal(b.shape, dtype=np.float32) for b in base] for _ in range(3)]
    coeffs = [1.0, 0.5, 3.0]  # (1: the case that multiplies nothing)
    # Execute
    stream = RunningMean(base)
    for i, (u, c) in enumerate(zip(updates, coeffs, strict=True)):
        stream.fold(f"u{i}", u, base, c, 1.0)
    # Assert: each element is sum_i c_i * (w_i - b) in float64, in fold order, bit for bit
    expected = np.zeros(base[0].size + 3)
    for u, c in zip(updates, coeffs, strict=True):
        expected += c * np.subtract(np.concatenate(u), np.concatenate(base), dtype=np.float64)
    got = stream.mean()
    exact = np.split(expected / 3.0, [base[0].size])
    for g, e, b in zip(got, exact, base, strict=True):
        np.testing.assert_array_equal(g, e.astype(b.dtype))


def test_updates_on_several_bases_fold_to_the_sum_of_their_own_deltas() -> None:
    # Prepare: FedBuff's case: updates built on three versions, staleness-discounted weights
    rng = np.random.default_rng(3)
    bases = [[rng.standard_normal(1000, dtype=np.float32) * 50, np.ones(7, np.float32)]]
    for _ in range(2):
        bases.append([b + rng.standard_normal(b.shape, dtype=np.float32) for b in bases[-1]])
    folds = []
    for i in range(6):
        base = bases[i % 3]
        update = [b + (rng.standard_normal(b.shape) * 1e-3).astype(np.float32) for b in base]
        folds.append((update, base, 1.0 / np.sqrt(1.0 + i % 3)))
    # Execute
    stream = RunningMean(bases[0])
    for i, (update, base, coeff) in enumerate(folds):
        stream.fold(f"u{i}", update, base, coeff, 1.0)
    got = stream.mean()
    # Assert: each update's own delta, weighted; exact to far below float32 rounding of the
    # deltas (a sum of the weights that lost the bases' terms would be off by ~50 / 6)
    for t, g in enumerate(got):
        expected = sum(c * np.subtract(u[t], b[t], dtype=np.float64) for u, b, c in folds) / len(
            folds
        )
        np.testing.assert_allclose(g, expected.astype(np.float32), rtol=1e-6, atol=1e-12)


def test_the_mean_by_blocks_is_the_mean_of_the_whole_sum_bit_for_bit() -> None:
    # Prepare: tensors of several blocks and a ragged tail, bases of two versions (one folded
    # flat), coefficient sums of 1 and of 2.5
    from fedserver.strategies.streaming import _STEP

    rng = np.random.default_rng(11)
    old = [rng.standard_normal(2 * _STEP + 3, dtype=np.float32), np.ones(5, np.float32)]
    new = [b + rng.standard_normal(b.shape, dtype=np.float32) for b in old]
    flat_new = [np.concatenate(new)]
    stream = RunningMean(old)
    stream.fold("a", [b + np.float32(0.5) for b in old], old, 1.0, 1.0)
    stream.fold("b", [b * np.float32(1.5) for b in new], new, 2.0, 1.0)
    stream.fold("c", [np.concatenate(new) * np.float32(0.25)], flat_new, 0.5, 1.0)
    # Execute: no correction (by blocks) against a zero one (the whole sum's path)
    by_blocks = stream.mean()
    whole = stream.mean([(old, old, 0.0)])
    # Assert
    for a, b in zip(by_blocks, whole, strict=True):
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_tiny_deltas_of_large_weights_keep_their_precision() -> None:
    # Prepare: weights of ~1e3 moved by ~1e-4 (a few float32 ulps), sample weights
    rng = np.random.default_rng(5)
    base = [(rng.standard_normal(5000) * 1e3).astype(np.float32)]
    updates = []
    for _ in range(4):
        toward = (rng.choice([-1.0, 1.0], 5000) * np.inf).astype(np.float32)
        updates.append([np.nextafter(base[0], toward)])
    assert updates[0][0].dtype == np.float32 and np.all(updates[0][0] != base[0])
    samples = [3.0, 10.0, 1.0, 7.0]
    # Execute
    stream = RunningMean(base)
    for i, (u, n) in enumerate(zip(updates, samples, strict=True)):
        stream.fold(f"u{i}", u, base, n, n)
    got = stream.mean()[0]
    # Assert: the exact weighted mean of the one-ulp deltas, to float32 rounding of it
    exact = np.zeros(base[0].size)
    for u, n in zip(updates, samples, strict=True):
        exact += n * np.subtract(u[0], base[0], dtype=np.float64)
    exact /= sum(samples)
    np.testing.assert_allclose(got, exact.astype(np.float32), rtol=1e-6, atol=0)
    assert np.count_nonzero(got) > 4000  # (the deltas did not vanish into the weights)


def test_a_model_folded_as_one_flat_array_gives_the_same_sum_exactly() -> None:
    # Prepare: the server folds a model of many small tensors as one flat array
    base = [np.asarray(a) for a in make_model(2).values()]
    updates = [[np.asarray(a) for a in _trained(make_model(2), i, 0.5).values()] for i in range(4)]

    def flat(arrays: list[np.ndarray]) -> list[np.ndarray]:
        return [np.concatenate([a.reshape(-1) for a in arrays])]

    # Execute: one stream per tensor, one flat, one mixing both, one of float64 flat deltas
    per_tensor, flattened, mixed = RunningMean(base), RunningMean(base), RunningMean(base)
    deltas = RunningMean(base)
    for i, u in enumerate(updates):
        per_tensor.fold(f"u{i}", u, base, i + 1.0, 1.0)
        flattened.fold(f"u{i}", flat(u), flat(base), i + 1.0, 1.0)
        if i % 2:
            mixed.fold(f"u{i}", flat(u), flat(base), i + 1.0, 1.0)
        else:
            mixed.fold(f"u{i}", u, base, i + 1.0, 1.0)
        delta = np.subtract(flat(u)[0], flat(base)[0], dtype=np.float64)
        deltas.fold_delta(f"u{i}", delta, i + 1.0, 1.0)
    # Assert: the same float64 sums, so bit-identical means, in the model's shapes
    expected = per_tensor.mean()
    for got in (flattened.mean(), mixed.mean(), deltas.mean()):
        for e, g in zip(expected, got, strict=True):
            assert g.shape == e.shape and g.dtype == e.dtype
            np.testing.assert_array_equal(g, e)
    with pytest.raises(ValueError, match="elements"):
        per_tensor.fold("bad", [np.zeros(3, np.float32)], [np.zeros(3, np.float32)], 1.0, 1.0)
    with pytest.raises(ValueError, match="delta"):
        deltas.fold_delta("bad", np.zeros(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="already folded"):
        deltas.fold_delta("u0", np.zeros_like(delta), 1.0, 1.0)


def test_the_coordinator_measures_a_flattened_update_as_it_measures_its_tensors() -> None:
    base = [np.asarray(a) for a in make_model(3).values()]
    update = [np.asarray(a) for a in _trained(make_model(3), 9, 0.5).values()]
    flat_u = [np.concatenate([a.reshape(-1) for a in update])]
    flat_b = [np.concatenate([a.reshape(-1) for a in base])]
    per_tensor = coordinator._distance(update, base)
    deltas = [(u - b).astype(np.float64).reshape(-1) for u, b in zip(update, base, strict=True)]
    reference = float(np.sqrt(sum(float(np.dot(d, d)) for d in deltas)))  # (float32 deltas)
    assert coordinator._distance(flat_u, flat_b) == pytest.approx(per_tensor, rel=1e-12)
    assert per_tensor == pytest.approx(reference, rel=1e-12)


@pytest.mark.asyncio
async def test_streamed_fedavg_equals_the_batch_rule_across_a_restart(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Execute: the same two rounds with the running sum and with the batch rule
    with caplog.at_level("INFO", logger="fedserver"):
        streamed, memory_streamed = await _fedavg_run(tmp_path, streaming=True)
    bounded = [r for r in caplog.records if r.getMessage() == "update_bounded"]
    batch, memory_batch = await _fedavg_run(tmp_path, streaming=False)
    # Assert: the same versions (to float32 rounding); the streamed rounds held no update
    for s, b in zip(streamed, batch, strict=True):
        for name in s:
            np.testing.assert_allclose(s[name], b[name], rtol=2e-6, atol=2e-6)
    assert memory_streamed == 0 and memory_batch > 0
    assert len(bounded) == 1  # r3's long update was scaled down to the bound
    assert not np.allclose(streamed[1]["fc1.bias"], streamed[0]["fc1.bias"])


@pytest.mark.asyncio
async def test_streamed_fedbuff_equals_the_batch_rule_with_stale_updates(
    server_factory: Any,
) -> None:
    # Prepare: FedBuff with a buffer of 2 and s(t) = (1 + t)^-0.5
    params = {"buffer_size": 2, "staleness": "polynomial", "a": 0.5}
    strategy = make_strategy("fedbuff", params)
    async with server_factory(strategy="fedbuff", strategy_params=params, rounds=10) as srv:
        fast, other, slow = srv.client("f"), srv.client("o"), srv.client("s")
        for c in (fast, other, slow):
            await c.join()
        initial = make_model(4)
        await srv.publish_initial(initial)
        # Execute: v1 from two fresh updates, then a slow one on v0 shares a buffer with a
        # fresh one on v1
        a, b = _trained(initial, 1, 0.1), _trained(initial, 2, 0.2)
        await fast.push(a, base_version=0, num_samples=1)
        await other.push(b, base_version=0, num_samples=1)
        v1 = (await fast.wait_for_model(0, timeout=10)).weights
        c, d = _trained(initial, 3, 0.15), _trained(v1, 4, 0.1)
        await slow.push(c, base_version=0, num_samples=1)
        await fast.push(d, base_version=1, num_samples=1)
        v2 = (await fast.wait_for_model(1, timeout=10)).weights
        for x in (fast, other, slow):
            await x.close()

    # Assert: what the batch rule gives on the same deltas and stalenesses
    def update(cid: str, w: Model, base: Model, staleness: int) -> ClientUpdate:
        ws = [np.asarray(w[k]) for k in initial]
        bs = [np.asarray(base[k]) for k in initial]
        delta = [x - y for x, y in zip(ws, bs, strict=True)]
        return ClientUpdate(
            client_id=cid, weights=ws, delta=delta, num_samples=1, staleness=staleness
        )

    g0 = [np.asarray(initial[k]) for k in initial]
    e1 = strategy.aggregate(g0, [update("f", a, initial, 0), update("o", b, initial, 0)])
    e2 = strategy.aggregate(e1, [update("s", c, initial, 1), update("f", d, v1, 0)])
    for name, x1, x2 in zip(initial, e1, e2, strict=True):
        np.testing.assert_allclose(v1[name], x1, rtol=2e-6, atol=2e-6)
        np.testing.assert_allclose(v2[name], x2, rtol=2e-6, atol=2e-6)


@pytest.mark.asyncio
async def test_a_large_batch_has_its_files_removed_after_the_commit(
    server_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: every batch counts as large
    monkeypatch.setattr(coordinator, "_REMOVE_INLINE", 0)
    async with server_factory(rounds=1, min_clients=2) as srv:
        a, b = srv.client("a"), srv.client("b")
        await a.join()
        await b.join()
        initial = make_model(6)
        await srv.publish_initial(initial)
        # Execute
        await a.push(_trained(initial, 1, 0.1), base_version=0, num_samples=1)
        await b.push(_trained(initial, 2, 0.1), base_version=0, num_samples=1)
        v1 = await a.wait_for_model(0, timeout=10)
        for _ in range(100):  # bounded: 10 s
            if not list(srv.store.updates.glob("*.fedrlt")):
                break
            await asyncio.sleep(0.1)
        leftovers = list(srv.store.updates.glob("*.fedrlt"))
        spares = list(srv.store.updates.glob(".spare.*.tmp"))
        await a.close()
        await b.close()
    # Assert: version 1 published, and both files gone once the removal ran (kept as spares
    # for the next round's updates at most)
    assert v1.version == 1 and leftovers == [] and len(spares) <= 2
