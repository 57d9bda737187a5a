"""Domain errors of the federation server.

The coordinator raises these; ``fedserver.transport`` turns each into its gRPC status code and
``fedrl-error`` name, both taken from the error's ``refusal`` (a member of the vocabulary both
sides share, :class:`fedrl.errors.Refusal`), so handlers never pick status codes themselves.
Messages are written for the person running the robot: they say what was wrong and what to do.
"""

from __future__ import annotations

from typing import ClassVar

from fedrl.errors import Refusal


class FederationError(Exception):
    """Base class: a request the server refuses, leaving its state untouched."""

    refusal: ClassVar[Refusal]
    """What the client is told (status code and error name); every subclass sets it."""


class InvalidUpdateError(FederationError):
    """The update's tensors do not fit the global model (names, shapes, dtypes, NaN/Inf)."""

    refusal = Refusal.INVALID_UPDATE


class PayloadTooLargeError(FederationError):
    """The announced upload exceeds the server's ``max_upload_bytes``."""

    refusal = Refusal.PAYLOAD_TOO_LARGE


class CorruptTransferError(FederationError):
    """The transfer was truncated, over-long or failed its checksum."""

    refusal = Refusal.CORRUPT_TRANSFER


class StaleUpdateError(FederationError):
    """The update was built on a global version the strategy no longer accepts, or its robot
    was not sampled for the open round (``fedserver.sampling``)."""

    refusal = Refusal.STALE_UPDATE


class DuplicateUpdateError(FederationError):
    """The client already contributed to this round (or from this base version)."""

    refusal = Refusal.DUPLICATE_UPDATE


class UnknownClientError(FederationError):
    """The client has not joined (or has left): it must call Join first."""

    refusal = Refusal.UNKNOWN_CLIENT


class OutOfOrderError(FederationError):
    """The call does not fit the run's current state (e.g. no global model yet)."""

    refusal = Refusal.OUT_OF_ORDER


class RunCompleteError(FederationError):
    """The run has produced all its versions and takes no more updates."""

    refusal = Refusal.RUN_COMPLETE


class InvalidRequestError(FederationError):
    """A request field is malformed or too large (capabilities, metrics, reasons)."""

    refusal = Refusal.INVALID_REQUEST


class UnauthenticatedError(FederationError):
    """The call carries no valid credential (no token or certificate, or an unknown one)."""

    refusal = Refusal.UNAUTHENTICATED


class PermissionDeniedError(FederationError):
    """The credential is valid but does not allow this call (another robot's id, a revoked
    credential, a robot uploading the initial model)."""

    refusal = Refusal.PERMISSION_DENIED


class ServerBusyError(FederationError):
    """A limit was reached (join rate, concurrent calls, upload memory): retry later."""

    refusal = Refusal.SERVER_BUSY


class TransferTimeoutError(FederationError):
    """An upload stalled (no data for too long) or exceeded its time limit, and was cut."""

    refusal = Refusal.TRANSFER_TIMEOUT


class StorageError(FederationError):
    """The server could not persist the request (disk full, I/O error); nothing of it was
    kept, and the same request succeeds once the server's storage recovers: retry."""

    refusal = Refusal.STORAGE_ERROR
