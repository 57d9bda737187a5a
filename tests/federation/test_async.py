"""Asynchronous federation over real gRPC: fast clients keep advancing the version while a slow
client's late update is mixed in (FedAsync), buffered (FedBuff) or rejected as too stale."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from fed_helpers import Model, make_model

from fedclient.client import FederationClient, StaleUpdateError

pytestmark = pytest.mark.asyncio


def _plus(model: Model, amount: float) -> Model:
    return {k: (v + np.float32(amount)).astype(np.float32) for k, v in model.items()}


async def _fast_push(client: FederationClient, amount: float) -> int:
    """Pull whatever version is current, add ``amount``, push; returns the base version."""
    model = await client.pull(-1)
    assert model is not None
    await client.push(_plus(model.weights, amount), base_version=model.version, num_samples=1)
    return model.version


async def test_fedasync_mixes_a_stale_update_with_a_staleness_discount(
    server_factory: Any,
) -> None:
    # Prepare: alpha 0.5, s(t) = (1 + t)^-0.5, updates up to 5 versions stale accepted
    params = {"alpha": 0.5, "staleness": "polynomial", "a": 0.5, "max_staleness": 5}
    # norm_bound off: this is the strategy's math on a deliberately long delta (10x the others)
    async with server_factory(
        strategy="fedasync", strategy_params=params, rounds=10, norm_bound=0
    ) as srv:
        fast, slow = srv.client("fast"), srv.client("slow")
        info = await fast.join()
        await slow.join()
        initial = make_model(0)
        await srv.publish_initial(initial)
        slow_base = await slow.pull(-1)
        assert slow_base is not None and slow_base.version == 0
        # Execute: the fast robot advances the model four times while the slow one trains
        bases = [await _fast_push(fast, 1.0) for _ in range(4)]
        current = await fast.pull(-1)
        slow_model = _plus(slow_base.weights, 10.0)
        await slow.push(slow_model, base_version=0, num_samples=1)
        after = await fast.pull(4)
        # Assert: versions advanced on every fast update; the late one is mixed with a_t
        assert not info.synchronous and bases == [0, 1, 2, 3]
        assert current is not None and current.version == 4
        assert after is not None and after.version == 5
        a_t = 0.5 * (1 + 4) ** -0.5
        for name in initial:
            expected = (1 - a_t) * current.weights[name] + a_t * slow_model[name]
            np.testing.assert_allclose(after.weights[name], expected, rtol=1e-5, atol=1e-5)
        await fast.close()
        await slow.close()


async def test_fedasync_rejects_updates_beyond_max_staleness(server_factory: Any) -> None:
    params = {"alpha": 0.5, "max_staleness": 2}
    async with server_factory(strategy="fedasync", strategy_params=params, rounds=10) as srv:
        fast, slow = srv.client("fast"), srv.client("slow")
        await fast.join()
        await slow.join()
        await srv.publish_initial(make_model(1))
        old = await slow.pull(-1)
        assert old is not None
        for _ in range(3):
            await _fast_push(fast, 1.0)
        with pytest.raises(StaleUpdateError, match=r"3 versions stale .* accepts at most 2"):
            await slow.push(_plus(old.weights, 1.0), base_version=0, num_samples=1)
        assert srv.coordinator.status().global_version == 3
        await fast.close()
        await slow.close()


async def test_fedbuff_buffers_and_scales_a_stale_delta(server_factory: Any) -> None:
    # Prepare: buffer of 2, s(t) = (1 + t)^-0.5, plain server step
    params = {"buffer_size": 2, "staleness": "polynomial", "a": 0.5}
    # norm_bound off: this is the strategy's math on a deliberately long delta
    async with server_factory(
        strategy="fedbuff", strategy_params=params, rounds=10, norm_bound=0
    ) as srv:
        f1, f2, slow = srv.client("f1"), srv.client("f2"), srv.client("slow")
        for c in (f1, f2, slow):
            await c.join()
        initial = make_model(2)
        await srv.publish_initial(initial)
        slow_base = await slow.pull(-1)
        assert slow_base is not None
        # Execute: two buffers of fast updates -> versions 1 and 2
        for _ in range(2):
            model = await f1.pull(-1)
            assert model is not None
            await f1.push(_plus(model.weights, 1.0), base_version=model.version, num_samples=1)
            assert srv.coordinator.status().pending_updates == 1  # waiting for a full buffer
            await f2.push(_plus(model.weights, 3.0), base_version=model.version, num_samples=1)
        v2 = await f1.pull(1)
        assert v2 is not None and v2.version == 2
        # ... then the slow update (staleness 2) shares a buffer with a fresh one
        await slow.push(_plus(slow_base.weights, 4.0), base_version=0, num_samples=1)
        await f1.push(_plus(v2.weights, 1.0), base_version=2, num_samples=1)
        v3 = await f1.pull(2)
        # Assert: v1 = v0 + 2, v2 = v1 + 2, v3 = v2 + mean(s(2) * 4, s(0) * 1)
        assert v3 is not None and v3.version == 3
        expected_step = (4.0 * 3**-0.5 + 1.0) / 2
        for name in initial:
            np.testing.assert_allclose(v2.weights[name], initial[name] + 4.0, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(
                v3.weights[name], v2.weights[name] + expected_step, rtol=1e-5, atol=1e-5
            )
        for c in (f1, f2, slow):
            await c.close()
