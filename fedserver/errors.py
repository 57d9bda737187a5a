"""Domain errors of the federation server.

The coordinator raises these; ``fedserver.transport`` maps each to one gRPC status code in a
single table, so handlers never pick status codes themselves. Messages are written for the
person running the robot: they say what was wrong and what to do.
"""

from __future__ import annotations


class FederationError(Exception):
    """Base class: a request the server refuses, leaving its state untouched."""


class InvalidUpdateError(FederationError):
    """The update's tensors do not fit the global model (names, shapes, dtypes, NaN/Inf)."""


class PayloadTooLargeError(FederationError):
    """The announced upload exceeds the server's ``max_upload_bytes``."""


class CorruptTransferError(FederationError):
    """The transfer was truncated, over-long or failed its checksum."""


class StaleUpdateError(FederationError):
    """The update was built on a global version the strategy no longer accepts."""


class DuplicateUpdateError(FederationError):
    """The client already contributed to this round (or from this base version)."""


class UnknownClientError(FederationError):
    """The client has not joined (or has left): it must call Join first."""


class OutOfOrderError(FederationError):
    """The call does not fit the run's current state (e.g. no global model yet)."""


class RunCompleteError(FederationError):
    """The run has produced all its versions and takes no more updates."""


class InvalidRequestError(FederationError):
    """A request field is malformed or too large (ids, capabilities, metrics, reasons)."""


class UnauthenticatedError(FederationError):
    """The call carries no valid credential (no token or certificate, or an unknown one)."""


class PermissionDeniedError(FederationError):
    """The credential is valid but does not allow this call (another robot's id, a revoked
    credential, a robot uploading the initial model)."""


class ServerBusyError(FederationError):
    """A limit was reached (join rate, concurrent calls, upload memory): retry later."""


class TransferTimeoutError(FederationError):
    """An upload stalled (no data for too long) or exceeded its time limit, and was cut."""


class StorageError(FederationError):
    """The server could not persist the request (disk full, I/O error); nothing of it was
    kept, and the same request succeeds once the server's storage recovers: retry."""
