"""``FederationClient``: join, pull the global model, push updates, leave — robustly.

Every call retries transport failures (server restarting, connection dropped, deadline) with
bounded exponential backoff and jitter, up to ``RetryPolicy.max_elapsed`` seconds, then raises
``TransportError``. The channel's own reconnect backoff is held to ``RetryPolicy.max_delay``
too, so a server that comes back is reached within one or two of those (gRPC's default waits
up to 120 s between connection attempts, failing every call meanwhile).

Uploads carry a client-chosen ``update_id``; a retry re-sends the same id, and the server
answers a repeat with the original acknowledgement, so an update is never counted twice even
when the first reply was lost. If the server answers that it does not know this client (its
registry was reset, or the robot was silent long enough to expire), the client joins again
once and retries. A busy server (a limit reached) or one whose disk failed is retried the
same way; a refused credential is not, nor a server certificate that does not verify (for
another name than the address, or from another CA: :class:`CertificateError`). gRPC's reason
for a failure is logged the first time and whenever it changes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import re
import time
import uuid
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from fedclient.credentials import ClientCredentials
from fedclient.transport import (
    AuthenticationError,
    CertificateError,
    DuplicateUpdateError,
    FederationClientError,
    GlobalModel,
    InvalidRequestError,
    NotModified,
    OutOfOrderError,
    PermissionDeniedError,
    PushResult,
    RejectedError,
    RetryLaterError,
    RunCompleteError,
    RunInfo,
    StaleUpdateError,
    StatusInfo,
    Transport,
    TransportError,
    UnknownClientError,
)
from fedrl.codec import DEFAULT_MIN_TRANSFER_RATE
from fedrl.wire import SMALL_EXCHANGE_BYTES

__all__ = [
    "AuthenticationError",
    "CertificateError",
    "ClientCredentials",
    "DuplicateUpdateError",
    "FederationClient",
    "FederationClientError",
    "GlobalModel",
    "InvalidRequestError",
    "LeftOut",
    "OutOfOrderError",
    "PermissionDeniedError",
    "PushResult",
    "RejectedError",
    "RetryLaterError",
    "RetryPolicy",
    "RunCompleteError",
    "RunInfo",
    "StaleUpdateError",
    "StatusInfo",
    "TransportError",
    "UnknownClientError",
]

log = logging.getLogger("fedclient")
T = TypeVar("T")
_UNVERIFIED = re.compile(
    r"hostname verification check failed|certificate[ _]verify[ _]failed", re.IGNORECASE
)
"""gRPC's words for a server certificate the robot does not accept (BoringSSL's and OpenSSL's
spelling); one outside its validity period is not matched: a robot whose clock is not yet
set (a boot without a real-time clock) is retried until it is."""
_VALIDITY = re.compile(r"not yet valid|expired", re.IGNORECASE)
DEFAULT_MAX_MODEL_BYTES = 1 << 30
"""Largest global model a client accepts unless told its expected size (1 GiB)."""


@dataclass(frozen=True)
class LeftOut:
    """:meth:`FederationClient.pull_if_selected`'s answer for a newer version whose round
    did not select this robot: the version, without its weights."""

    version: int


@dataclass(frozen=True, kw_only=True)
class RetryPolicy:
    """Bounded exponential backoff for transport failures."""

    initial: float = 0.2
    """First delay in seconds."""
    factor: float = 2.0
    """Multiplier per attempt."""
    max_delay: float = 5.0
    """Cap on one delay."""
    max_elapsed: float = 120.0
    """Give up (raise ``TransportError``) after retrying this long."""
    jitter: float = 0.2
    """Each delay is scaled by a random factor in [1 - jitter, 1 + jitter]."""

    def __post_init__(self) -> None:
        if self.initial <= 0 or self.max_delay < self.initial:
            raise ValueError("RetryPolicy needs 0 < initial <= max_delay")
        if self.factor < 1:
            raise ValueError(f"RetryPolicy.factor must be >= 1, got {self.factor}")
        if self.max_elapsed < 0:
            raise ValueError(f"RetryPolicy.max_elapsed must be >= 0, got {self.max_elapsed}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"RetryPolicy.jitter must be in [0, 1), got {self.jitter}")


class FederationClient:
    """An asyncio client of one federation server (use as ``async with``)."""

    def __init__(
        self,
        target: str,
        client_id: str,
        *,
        capabilities: Mapping[str, str] | None = None,
        retry: RetryPolicy | None = None,
        call_timeout: float = 60.0,
        credentials: ClientCredentials | None = None,
        max_model_bytes: int = DEFAULT_MAX_MODEL_BYTES,
        keepalive: float = 30.0,
        small_exchange_bytes: int = SMALL_EXCHANGE_BYTES,
        min_transfer_rate: float = DEFAULT_MIN_TRANSFER_RATE,
    ) -> None:
        """``call_timeout``: seconds one call may take (besides its long-poll), and a call
        that moves a model also the model's bytes at ``min_transfer_rate`` bytes per second
        (1 MB/s by default: lower it for a slower link, or a transfer cut off at its deadline
        is retried from its first byte, again and again).

        ``small_exchange_bytes``: :meth:`push_and_pull` sends updates of up to this many
        tensor bytes in one message each way (the server's ExchangeSmall), larger ones
        streamed (Exchange); 0 streams every update."""
        if max_model_bytes < 1:
            raise ValueError(f"max_model_bytes must be positive, got {max_model_bytes}")
        if not min_transfer_rate > 0:
            raise ValueError(f"min_transfer_rate must be positive, got {min_transfer_rate}")
        self.target = target
        self.client_id = client_id
        self.capabilities = dict(capabilities or {})
        self.retry = retry or RetryPolicy()
        self.call_timeout = call_timeout
        self.max_model_bytes = max_model_bytes
        """A download announcing more bytes is refused before anything is allocated."""
        self.run: RunInfo | None = None
        self._transport = Transport(
            target,
            credentials=credentials,
            keepalive=keepalive,
            small_exchange_bytes=small_exchange_bytes,
            reconnect_max_delay=self.retry.max_delay,  # (else gRPC's own, up to 120 s)
            min_transfer_rate=min_transfer_rate,
        )
        self._rng = random.Random()
        self._exchange_supported = True

    async def __aenter__(self) -> FederationClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._transport.close()

    # -- calls --------------------------------------------------------------------------------
    async def join(self) -> RunInfo:
        """Register with the server (idempotent) and learn the run's configuration."""
        self.run = await self._retrying(
            "join",
            lambda: self._transport.join(self.client_id, self.capabilities, self.call_timeout),
        )
        self._transport.chunk_bytes = self.run.chunk_bytes
        return self.run

    async def report(self, capabilities: Mapping[str, str]) -> RunInfo:
        """Replace the capabilities this client reports and join again to tell the server
        (e.g. ``{"docked": "true"}`` when the robot docks: a sampling server then leaves it
        out of its rounds; see ``fedserver.sampling``). Joins are rate-limited per robot by
        the server (a few at once, then about one per 10 s)."""
        self.capabilities = dict(capabilities)
        return await self.join()

    async def pull(self, after_version: int = -1, wait: float = 0.0) -> GlobalModel | None:
        """The global model if a version newer than ``after_version`` exists (long-polls up to
        ``wait`` seconds on the server); None if none appeared in time."""
        result = await self._retrying(
            "download",
            lambda: self._transport.download(
                self.client_id,
                after_version,
                wait,
                timeout=self.call_timeout,
                max_bytes=self.max_model_bytes,
            ),
        )
        return None if isinstance(result, NotModified) else result

    async def pull_if_selected(
        self, after_version: int = -1, wait: float = 0.0
    ) -> GlobalModel | LeftOut | None:
        """:meth:`pull`, but the weights of a newer version come only if its round selected
        this robot (a sampling server, ``fedserver --sample``) or it is the final model;
        otherwise :class:`LeftOut` names the version, and nothing else was sent. A server
        older than this option sends the model either way."""
        result = await self._retrying(
            "download",
            lambda: self._transport.download(
                self.client_id,
                after_version,
                wait,
                timeout=self.call_timeout,
                max_bytes=self.max_model_bytes,
                only_if_selected=True,
            ),
        )
        if isinstance(result, NotModified):
            return LeftOut(result.current_version) if result.not_selected else None
        return result

    async def wait_for_model(
        self, after_version: int = -1, *, timeout: float | None = None, poll: float = 20.0
    ) -> GlobalModel:
        """Long-poll until a version newer than ``after_version`` (or the final model) exists.

        Raises ``TimeoutError`` after ``timeout`` seconds (None: wait as long as it takes, in
        bounded long-polls, so the server is never held by one call).
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = poll if deadline is None else max(0.0, min(poll, deadline - time.monotonic()))
            model = await self.pull(after_version, wait=wait)
            if model is not None:
                return model
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"no global model newer than version {after_version} within {timeout} s"
                )

    async def push(
        self,
        weights: Mapping[str, npt.NDArray[np.generic]],
        *,
        base_version: int,
        num_samples: int,
        metrics: Mapping[str, float] | None = None,
        update_id: str | None = None,
        initial: bool = False,
    ) -> PushResult:
        """Upload a trained model built on ``base_version`` (or, with ``initial``, the first
        global model). Safe to retry: the same ``update_id`` is never counted twice."""
        uid = update_id or uuid.uuid4().hex
        return await self._retrying(
            "upload",
            lambda: self._transport.upload(
                client_id=self.client_id,
                update_id=uid,
                weights=weights,
                base_version=base_version,
                num_samples=num_samples,
                metrics=metrics or {},
                initial=initial,
                timeout=self.call_timeout,
            ),
        )

    async def push_and_pull(
        self,
        weights: Mapping[str, npt.NDArray[np.generic]],
        *,
        base_version: int,
        num_samples: int,
        metrics: Mapping[str, float] | None = None,
        update_id: str | None = None,
        wait: float = 0.0,
        only_if_selected: bool = False,
    ) -> tuple[PushResult, GlobalModel | LeftOut | None]:
        """:meth:`push` a trained update, then :meth:`pull` the version after
        ``base_version`` (long-polling up to ``wait`` s), in one call (the server's
        ``ExchangeSmall`` for a small model, else ``Exchange``): the server handles one call
        per round instead of two.

        The model is None if no newer version appeared in time, or if the download half
        failed after the update was acknowledged (the update stands: pull as usual). With
        ``only_if_selected``, a newer version whose round left this robot out comes as
        :class:`LeftOut` (see :meth:`pull_if_selected`). Against a server without Exchange
        this is :meth:`push` alone, and the model is None.
        """
        uid = update_id or uuid.uuid4().hex
        if self._exchange_supported:
            answer = await self._retrying(
                "upload",
                lambda: self._transport.exchange(
                    client_id=self.client_id,
                    update_id=uid,
                    weights=weights,
                    base_version=base_version,
                    num_samples=num_samples,
                    metrics=metrics or {},
                    after_version=base_version,
                    wait=wait,
                    only_if_selected=only_if_selected,
                    timeout=self.call_timeout,
                    max_bytes=self.max_model_bytes,
                ),
            )
            if answer is not None:
                result, model = answer
                if isinstance(model, NotModified):
                    return result, LeftOut(model.current_version) if model.not_selected else None
                return result, model
            log.info(
                "the server at %s has no Exchange: uploading and downloading apart", self.target
            )
            self._exchange_supported = False
        result = await self.push(
            weights,
            base_version=base_version,
            num_samples=num_samples,
            metrics=metrics,
            update_id=uid,
        )
        return result, None

    async def status(self) -> StatusInfo:
        return await self._retrying(
            "status", lambda: self._transport.status(self.client_id, self.call_timeout)
        )

    async def leave(self, reason: str = "") -> None:
        """Deregister; the open round stops waiting for this client. Unknown client is fine."""
        with contextlib.suppress(UnknownClientError):
            await self._retrying(
                "leave",
                lambda: self._transport.leave(self.client_id, reason, self.call_timeout),
                rejoin=False,
            )

    # -- retry loop ---------------------------------------------------------------------------
    async def _retrying(
        self, what: str, call: Callable[[], Awaitable[T]], *, rejoin: bool = True
    ) -> T:
        started = time.monotonic()
        delay = self.retry.initial
        rejoined = False
        attempt = 0
        reason = ""
        while True:
            attempt += 1
            try:
                return await call()
            except UnknownClientError:
                if not rejoin or rejoined or what == "join":
                    raise
                rejoined = True
                log.warning("%s: server does not know %s; joining again", what, self.client_id)
                await self.join()
                continue
            except (TransportError, RetryLaterError) as exc:  # not now: back off and retry
                self._refuse_unverified(what, exc)
                elapsed = time.monotonic() - started
                if elapsed + delay > self.retry.max_elapsed:
                    raise TransportError(
                        exc.code,
                        f"{what} to {self.target} failed after {attempt} attempts "
                        f"over {elapsed:.1f} s: {exc}",
                    ) from exc
                sleep = delay * self._rng.uniform(1 - self.retry.jitter, 1 + self.retry.jitter)
                # gRPC's reason the first time and when it changes, else only the code
                said = str(exc) if str(exc) != reason else exc.code.name
                reason = str(exc)
                log.info("%s failed (%s); retry %d in %.2f s", what, said, attempt, sleep)
                await asyncio.sleep(sleep)
                delay = min(delay * self.retry.factor, self.retry.max_delay)

    def _refuse_unverified(self, what: str, exc: FederationClientError) -> None:
        """Raise :class:`CertificateError` if ``exc`` is the server's certificate refused."""
        text = str(exc)
        unverified = _UNVERIFIED.search(text) and not _VALIDITY.search(text)
        if isinstance(exc, TransportError) and unverified:
            raise CertificateError(
                f"{what} to {self.target}: the server's TLS certificate does not verify "
                f"({text}); it must name the host of the address the robot uses and be "
                "signed by the CA of [server] tls_ca"
            ) from exc
