"""The refusals a federation server can answer with: one vocabulary for both sides.

Each member is one way a request can be refused. The server sends the member's ``wire_name``
in the ``fedrl-error`` trailing metadata (:data:`fedrl.wire.ERROR_METADATA_KEY`) together with
the gRPC status ``code``; the client reads the name back with :meth:`Refusal.from_wire`. The
server's status mapping (``fedserver.transport``) and the client's exception mapping
(``fedclient.transport``) are both built from this table, and a test holds them to it.

Adding a refusal is one line here (plus the server exception that raises it, which names its
member in ``refusal``). A client that has no exception class of its own for a refusal raises
its generic ``RejectedError`` carrying the code and message. The wire names are the server's
exception class names, as sent since version 0.1.
"""

from __future__ import annotations

import enum

import grpc


class Refusal(enum.Enum):
    """Why the server refused a request: ``(wire name, gRPC status code)``."""

    INVALID_UPDATE = ("InvalidUpdateError", grpc.StatusCode.INVALID_ARGUMENT)
    """The update's tensors do not fit the global model (names, shapes, dtypes, NaN/Inf), or
    an id or header field is malformed."""
    PAYLOAD_TOO_LARGE = ("PayloadTooLargeError", grpc.StatusCode.RESOURCE_EXHAUSTED)
    """The announced upload exceeds the server's ``max_upload_bytes``."""
    CORRUPT_TRANSFER = ("CorruptTransferError", grpc.StatusCode.DATA_LOSS)
    """The transfer was truncated, over-long or failed its checksum."""
    STALE_UPDATE = ("StaleUpdateError", grpc.StatusCode.FAILED_PRECONDITION)
    """The update was built on a global version the strategy no longer accepts, or (client
    sampling) its robot is not in the open round's cohort: either way it does not count, and
    the robot waits for the next version. (One refusal for both, so robots older than
    sampling wait too instead of stopping at a refusal they do not know.)"""
    DUPLICATE_UPDATE = ("DuplicateUpdateError", grpc.StatusCode.ALREADY_EXISTS)
    """The client already contributed to this round (or from this base version)."""
    UNKNOWN_CLIENT = ("UnknownClientError", grpc.StatusCode.NOT_FOUND)
    """The client has not joined (or has left): it must call Join first."""
    OUT_OF_ORDER = ("OutOfOrderError", grpc.StatusCode.FAILED_PRECONDITION)
    """The call does not fit the run's current state (e.g. no global model yet)."""
    RUN_COMPLETE = ("RunCompleteError", grpc.StatusCode.FAILED_PRECONDITION)
    """The run has produced all its versions and takes no more updates."""
    INVALID_REQUEST = ("InvalidRequestError", grpc.StatusCode.INVALID_ARGUMENT)
    """A request field other than the update is malformed or too large (capabilities,
    metrics, a leave reason)."""
    UNAUTHENTICATED = ("UnauthenticatedError", grpc.StatusCode.UNAUTHENTICATED)
    """The call carries no valid credential (no token or client certificate, or an unknown
    one)."""
    PERMISSION_DENIED = ("PermissionDeniedError", grpc.StatusCode.PERMISSION_DENIED)
    """The credential does not allow the call: another robot's id, a revoked credential, a
    robot uploading the initial model, an operator training."""
    SERVER_BUSY = ("ServerBusyError", grpc.StatusCode.RESOURCE_EXHAUSTED)
    """A limit was reached (join rate, calls in flight, upload memory): retry later."""
    TRANSFER_TIMEOUT = ("TransferTimeoutError", grpc.StatusCode.DEADLINE_EXCEEDED)
    """An upload stalled or a transfer took too long, and was cut: retry."""
    STORAGE_ERROR = ("StorageError", grpc.StatusCode.UNAVAILABLE)
    """The server's disk failed (full, I/O error); nothing was kept: retry later."""

    def __init__(self, wire_name: str, code: grpc.StatusCode) -> None:
        self.wire_name = wire_name
        self.code = code

    @property
    def retry_later(self) -> bool:
        """Whether the same request may succeed if sent again later (clients retry it)."""
        return self in _RETRY_LATER

    @classmethod
    def from_wire(cls, name: str) -> Refusal | None:
        """The refusal a ``fedrl-error`` value names (None for a name this version lacks)."""
        return _BY_WIRE_NAME.get(name)


_BY_WIRE_NAME = {r.wire_name: r for r in Refusal}
_RETRY_LATER = frozenset({Refusal.SERVER_BUSY, Refusal.TRANSFER_TIMEOUT, Refusal.STORAGE_ERROR})
