"""Admission control: rate limits, per-identity call counts and a memory budget.

Each refusal raises ``ServerBusyError`` (``RESOURCE_EXHAUSTED`` on the wire), which clients
treat as "retry later" with backoff. Everything here is event-loop-only (no locks needed).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

from fedserver.errors import ServerBusyError

_MB = 1 << 20


class TokenBucket:
    """``burst`` tokens, refilled at ``rate`` per second; each admitted event takes one."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate = rate
        self.burst = burst
        self._tokens = burst
        self._stamp = time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._stamp) * self.rate)
        self._stamp = now
        if self._tokens < 1:
            return False
        self._tokens -= 1
        return True

    @property
    def full(self) -> bool:
        elapsed = time.monotonic() - self._stamp
        return self._tokens + elapsed * self.rate >= self.burst


class JoinLimiter:
    """A server-wide join rate plus one per identity (so one credential cannot flood the
    registry's disk writes, and a whole fleet may still start at once)."""

    _SWEEP = 4096

    def __init__(
        self, rate: float, burst: int, per_identity: int, identity_interval: float
    ) -> None:
        self._global = TokenBucket(rate, burst)
        self._per_identity = per_identity
        self._interval = identity_interval
        self._buckets: dict[str, TokenBucket] = {}

    def admit(self, identity: str) -> None:
        bucket = self._buckets.get(identity)
        if bucket is None:
            if len(self._buckets) >= self._SWEEP:  # a full bucket is the same as none
                self._buckets = {k: b for k, b in self._buckets.items() if not b.full}
            bucket = self._buckets[identity] = TokenBucket(1.0 / self._interval, self._per_identity)
        if not bucket.take():
            raise ServerBusyError(
                f"{identity!r} joined too often (at most {self._per_identity} at once, then "
                f"one per {self._interval:g} s); retry later"
            )
        if not self._global.take():
            raise ServerBusyError("too many robots are joining right now; retry in a moment")


class CallLimiter:
    """At most ``limit`` calls of one kind in flight per identity."""

    def __init__(self, limit: int, what: str) -> None:
        self.limit = limit
        self.what = what
        self._active: dict[str, int] = {}

    @contextmanager
    def hold(self, identity: str) -> Iterator[None]:
        count = self._active.get(identity, 0)
        if count >= self.limit:
            raise ServerBusyError(
                f"{identity!r} already has {count} {self.what} in flight (the limit); "
                "retry once one has finished"
            )
        self._active[identity] = count + 1
        try:
            yield
        finally:
            left = self._active[identity] - 1
            if left:
                self._active[identity] = left
            else:
                del self._active[identity]


class MemoryBudget:
    """Bytes that may be reserved at once (receive buffers of uploads in flight)."""

    def __init__(self, limit_bytes: int, what: str) -> None:
        self.limit = limit_bytes
        self.what = what
        self.used = 0

    @contextmanager
    def reserve(self, nbytes: int) -> Iterator[None]:
        if self.used + nbytes > self.limit:
            raise ServerBusyError(
                f"{self.what} is full ({self.used / _MB:.0f} of {self.limit / _MB:.0f} MiB in "
                "use); retry in a moment"
            )
        self.used += nbytes
        try:
            yield
        finally:
            self.used -= nbytes
