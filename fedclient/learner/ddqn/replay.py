"""A preallocated ring buffer of transitions, sampled uniformly with replacement.

Every field lives in one numpy array allocated up front, so adding a transition is five row
writes and sampling a batch is five fancy-index gathers; nothing per transition is a Python
object. Observations are stored as float32 in their original shape.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.int64]


class ReplayBatch(NamedTuple):
    """A batch of transitions; every array's first axis is the batch."""

    obs: FloatArray
    """Observations, shape (B, *obs_shape)."""
    actions: IntArray
    """Actions taken, shape (B,)."""
    rewards: FloatArray
    """Rewards received, shape (B,)."""
    next_obs: FloatArray
    """Observations after the action, shape (B, *obs_shape)."""
    terminated: FloatArray
    """1.0 where ``next_obs`` is terminal (no bootstrapping), else 0.0; shape (B,). A time-limit
    truncation is *not* terminal: the value of ``next_obs`` still counts."""


_FIELDS = ReplayBatch._fields


class ReplayBuffer:
    """Fixed-capacity FIFO of transitions: once full, each new one overwrites the oldest."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...]) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.obs_shape = obs_shape
        self._arrays = ReplayBatch(
            obs=np.zeros((capacity, *obs_shape), dtype=np.float32),
            actions=np.zeros(capacity, dtype=np.int64),
            rewards=np.zeros(capacity, dtype=np.float32),
            next_obs=np.zeros((capacity, *obs_shape), dtype=np.float32),
            terminated=np.zeros(capacity, dtype=np.float32),
        )
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        obs: npt.ArrayLike,
        action: int,
        reward: float,
        next_obs: npt.ArrayLike,
        terminated: bool,
    ) -> None:
        """Store one transition, overwriting the oldest when the buffer is full."""
        i = self._next
        arrays = self._arrays
        arrays.obs[i] = obs
        arrays.actions[i] = action
        arrays.rewards[i] = reward
        arrays.next_obs[i] = next_obs
        arrays.terminated[i] = terminated
        self._next = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> ReplayBatch:
        """Draw ``batch_size`` stored transitions uniformly, with replacement.

        The returned arrays are fresh copies (safe to wrap with ``torch.from_numpy``).
        """
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        i = rng.integers(0, self._size, size=batch_size)
        a = self._arrays
        return ReplayBatch(a.obs[i], a.actions[i], a.rewards[i], a.next_obs[i], a.terminated[i])

    def state_dict(self) -> dict[str, np.ndarray]:
        """The stored transitions (oldest to newest is not implied) plus the write position."""
        state = {name: self._field(name)[: self._size] for name in _FIELDS}
        state["next"] = np.array(self._next, dtype=np.int64)
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what ``state_dict`` returned; the capacity and shapes must match."""
        missing = sorted({*_FIELDS, "next"} - set(state))
        if missing:
            raise ValueError(f"replay state is missing {', '.join(missing)}")
        size = len(state["obs"])
        next_index = int(state["next"])
        if size > self.capacity or not 0 <= next_index < self.capacity:
            raise ValueError(
                f"replay state holds {size} transitions (next {next_index}) "
                f"but the capacity is {self.capacity}"
            )
        for name in _FIELDS:
            array, stored = self._field(name), state[name]
            if stored.shape[1:] != array.shape[1:] or len(stored) != size:
                raise ValueError(
                    f"replay field {name} has shape {stored.shape}, "
                    f"expected {(size, *array.shape[1:])}"
                )
            array[:size] = stored
        self._size = size
        self._next = next_index

    def _field(self, name: str) -> np.ndarray:
        array: np.ndarray = getattr(self._arrays, name)
        return array
