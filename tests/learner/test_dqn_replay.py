"""The ring buffer: overwrite order, sampling, copies and its saved state."""

from __future__ import annotations

import numpy as np
import pytest

from fedclient.learner.ddqn import ReplayBuffer


def _fill(buffer: ReplayBuffer, count: int) -> None:
    """Transition i has obs [i, -i], next_obs [i+1, -i-1], action i % 3, reward i."""
    for i in range(count):
        obs = np.array([i, -i], dtype=np.float32)
        buffer.add(obs, i % 3, float(i), obs + np.array([1, -1]), terminated=i % 2 == 1)


def test_full_buffer_overwrites_the_oldest_transitions() -> None:
    buffer = ReplayBuffer(3, (2,))
    _fill(buffer, 5)
    assert len(buffer) == 3
    state = buffer.state_dict()
    # Slots 0 and 1 were overwritten by transitions 3 and 4; slot 2 still holds transition 2.
    np.testing.assert_array_equal(state["rewards"], [3.0, 4.0, 2.0])
    np.testing.assert_array_equal(state["actions"], [0, 1, 2])
    np.testing.assert_array_equal(state["terminated"], [1.0, 0.0, 0.0])
    assert int(state["next"]) == 2


def test_samples_come_only_from_stored_transitions_with_fields_kept_together() -> None:
    buffer = ReplayBuffer(4, (2,))
    _fill(buffer, 7)  # holds transitions 3, 4, 5, 6
    batch = buffer.sample(500, np.random.default_rng(0))
    assert set(batch.rewards.tolist()) == {3.0, 4.0, 5.0, 6.0}
    np.testing.assert_array_equal(batch.obs[:, 0], batch.rewards)
    np.testing.assert_array_equal(batch.next_obs[:, 0], batch.rewards + 1)
    np.testing.assert_array_equal(batch.actions, batch.rewards.astype(np.int64) % 3)
    np.testing.assert_array_equal(batch.terminated, batch.rewards % 2)


def test_batch_types_and_shapes() -> None:
    buffer = ReplayBuffer(10, (2, 3))
    buffer.add(np.ones((2, 3)), 1, 0.5, np.zeros((2, 3)), terminated=True)
    batch = buffer.sample(4, np.random.default_rng(0))
    assert batch.obs.shape == batch.next_obs.shape == (4, 2, 3)
    assert batch.obs.dtype == batch.rewards.dtype == batch.terminated.dtype == np.float32
    assert batch.actions.dtype == np.int64
    assert batch.actions.shape == batch.rewards.shape == batch.terminated.shape == (4,)


def test_sampling_is_seeded_and_returns_copies() -> None:
    buffer = ReplayBuffer(50, (2,))
    _fill(buffer, 50)
    first = buffer.sample(8, np.random.default_rng(42))
    again = buffer.sample(8, np.random.default_rng(42))
    np.testing.assert_array_equal(first.rewards, again.rewards)
    first.obs[:] = -99.0
    assert (buffer.state_dict()["obs"] != -99.0).all()


def test_empty_buffer_cannot_be_sampled() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, (2,)).sample(1, np.random.default_rng(0))


@pytest.mark.parametrize("count", [2, 5])
def test_state_round_trip_restores_contents_and_write_position(count: int) -> None:
    buffer = ReplayBuffer(3, (2,))
    _fill(buffer, count)
    restored = ReplayBuffer(3, (2,))
    restored.load_state_dict(buffer.state_dict())
    assert len(restored) == len(buffer)
    for name, array in buffer.state_dict().items():
        np.testing.assert_array_equal(restored.state_dict()[name], array)
    # The next write lands in the same slot in both.
    for b in (buffer, restored):
        b.add(np.zeros(2), 0, 100.0, np.zeros(2), terminated=False)
    np.testing.assert_array_equal(restored.state_dict()["rewards"], buffer.state_dict()["rewards"])


def test_state_from_a_bigger_or_different_buffer_is_rejected() -> None:
    big = ReplayBuffer(5, (2,))
    _fill(big, 5)
    with pytest.raises(ValueError, match="capacity is 3"):
        ReplayBuffer(3, (2,)).load_state_dict(big.state_dict())
    with pytest.raises(ValueError, match="replay field obs"):
        ReplayBuffer(5, (3,)).load_state_dict(big.state_dict())
    with pytest.raises(ValueError, match="missing next"):
        state = big.state_dict()
        del state["next"]
        ReplayBuffer(5, (2,)).load_state_dict(state)
