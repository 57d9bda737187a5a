"""Admission control: rate limits, per-identity call counts, memory budgets.

Each refusal raises ``ServerBusyError`` (``RESOURCE_EXHAUSTED`` on the wire), which clients
treat as "retry later" with backoff. Everything here is event-loop-only (no locks needed).
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager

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


class TransferQueue:
    """Bytes that transfers in flight may hold at once (the send buffers of downloads, the
    receive buffers of uploads). A transfer past it waits its turn (first come, first served)
    instead of being refused; one always goes through, whatever its size. Without it a
    thousand robots downloading a 4 MB model at once had the server buffer 4 GB; a thousand
    uploading one had a third of them refused each round, each refusal a call and a partial
    send repeated (an upload that waits is held back by gRPC's flow control instead: the
    robot's sends block once the stream's window is full)."""

    def __init__(self, limit_bytes: int) -> None:
        self.limit = limit_bytes
        self.used = 0
        self._waiters: deque[tuple[int, asyncio.Future[None]]] = deque()

    def _fits(self, nbytes: int) -> bool:
        return self.used == 0 or self.used + nbytes <= self.limit

    def _wake(self) -> None:
        while self._waiters and self._fits(self._waiters[0][0]):
            nbytes, waiter = self._waiters.popleft()
            if not waiter.done():
                self.used += nbytes
                waiter.set_result(None)

    @asynccontextmanager
    async def hold(self, nbytes: int) -> AsyncIterator[None]:
        await self.acquire(nbytes)
        try:
            yield
        finally:
            self.release(nbytes)

    async def acquire(self, nbytes: int) -> None:
        """Wait until ``nbytes`` fit (a cancelled wait leaves nothing held)."""
        if not self._waiters and self._fits(nbytes):
            self.used += nbytes
            return
        waiter = asyncio.get_running_loop().create_future()
        self._waiters.append((nbytes, waiter))
        try:
            await waiter
        except asyncio.CancelledError:
            if waiter.done() and not waiter.cancelled():  # granted as it was cancelled
                self.release(nbytes)
            elif (nbytes, waiter) in self._waiters:
                self._waiters.remove((nbytes, waiter))
            raise

    def release(self, nbytes: int) -> None:
        self.used -= nbytes
        self._wake()

    @asynccontextmanager
    async def hold_within(self, nbytes: int, wait: float, what: str) -> AsyncIterator[None]:
        """:meth:`hold`, waiting at most ``wait`` seconds for room; past that the caller is
        refused (``ServerBusyError``: retry later), ``what`` naming the budget."""
        if not self._waiters and self._fits(nbytes):  # (room now: no timer armed and
            self.used += nbytes  # cancelled, for every upload of a 1,000-robot round)
        else:
            try:
                async with asyncio.timeout(wait):
                    await self.acquire(nbytes)
            except TimeoutError:
                raise ServerBusyError(
                    f"{what} is full ({self.used / _MB:.0f} of {self.limit / _MB:.0f} MiB in "
                    f"use, {len(self._waiters)} waiting) and stayed full for {wait:g} s; retry "
                    "in a moment"
                ) from None
        try:
            yield
        finally:
            self.release(nbytes)
