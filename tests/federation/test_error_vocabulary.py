"""The refusals the server sends and the exceptions the client raises come from one table."""

from __future__ import annotations

import grpc
import pytest

from fedclient import transport as client
from fedrl.errors import Refusal
from fedrl.wire import ERROR_METADATA_KEY
from fedserver import errors as server


def _server_errors() -> list[type[server.FederationError]]:
    found, todo = [], list(server.FederationError.__subclasses__())
    while todo:
        cls = todo.pop()
        found.append(cls)
        todo += cls.__subclasses__()
    return found


def _refused(refusal_name: str, code: grpc.StatusCode) -> grpc.aio.AioRpcError:
    """What the client's channel raises for a refusal the server sent."""
    return grpc.aio.AioRpcError(
        code,
        grpc.aio.Metadata(),
        grpc.aio.Metadata((ERROR_METADATA_KEY, refusal_name)),
        details="refused for a reason",
    )


def test_every_server_error_names_its_own_refusal_and_each_refusal_has_one_error() -> None:
    classes = _server_errors()
    assert {cls.refusal for cls in classes} == set(Refusal)
    assert len(classes) == len(Refusal)
    for cls in classes:
        assert cls.refusal.wire_name == cls.__name__  # the names sent since version 0.1


# What a caller of the client library catches for each server error (the assertion: change it
# only together with the API).
EXPECTED = {
    "InvalidUpdateError": client.InvalidRequestError,
    "PayloadTooLargeError": client.InvalidRequestError,
    "CorruptTransferError": client.InvalidRequestError,
    "StaleUpdateError": client.StaleUpdateError,
    "DuplicateUpdateError": client.DuplicateUpdateError,
    "UnknownClientError": client.UnknownClientError,
    "OutOfOrderError": client.OutOfOrderError,
    "RunCompleteError": client.RunCompleteError,
    "InvalidRequestError": client.InvalidRequestError,
    "UnauthenticatedError": client.AuthenticationError,
    "PermissionDeniedError": client.PermissionDeniedError,
    "ServerBusyError": client.RetryLaterError,
    "TransferTimeoutError": client.RetryLaterError,
    "StorageError": client.RetryLaterError,
}


@pytest.mark.parametrize("cls", _server_errors(), ids=lambda c: c.__name__)
def test_each_server_error_reaches_the_client_as_its_exception(
    cls: type[server.FederationError],
) -> None:
    # Prepare: the status and name the server's transport sends for this error
    sent = _refused(cls.refusal.wire_name, cls.refusal.code)
    # Execute
    raised = client._translate(sent)
    # Assert
    assert type(raised) is EXPECTED[cls.__name__]
    assert isinstance(raised, client.RejectedError)
    assert raised.refusal is cls.refusal and raised.code == cls.refusal.code
    assert str(raised) == "refused for a reason"


def test_client_classes_claim_each_refusal_once() -> None:
    claimed = [r for c in client.RejectedError.__subclasses__() for r in c.refusals]
    assert sorted(claimed, key=str) == sorted(set(claimed), key=str)
    assert set(client.REJECTIONS) == set(Refusal)


def test_a_refusal_this_client_does_not_know_is_a_generic_rejection() -> None:
    # a newer server's refusal, e.g. one added after this client was released
    raised = client._translate(_refused("QuotaExceededError", grpc.StatusCode.PERMISSION_DENIED))
    assert type(raised) is client.RejectedError
    assert raised.refusal is None and raised.code == grpc.StatusCode.PERMISSION_DENIED


def test_transient_failures_stay_retryable_whatever_the_metadata() -> None:
    raised = client._translate(_refused("StaleUpdateError", grpc.StatusCode.UNAVAILABLE))
    assert isinstance(raised, client.TransportError)


def test_retry_later_refusals_are_retried_by_the_library() -> None:
    for refusal in (Refusal.SERVER_BUSY, Refusal.TRANSFER_TIMEOUT, Refusal.STORAGE_ERROR):
        raised = client._translate(_refused(refusal.wire_name, refusal.code))
        assert isinstance(raised, client.RetryLaterError) and refusal.retry_later
    assert not Refusal.PERMISSION_DENIED.retry_later
    # gRPC's own RESOURCE_EXHAUSTED (no fedrl-error: e.g. the concurrent-RPC limit) is retried
    own = grpc.aio.AioRpcError(
        grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.aio.Metadata(), grpc.aio.Metadata()
    )
    assert isinstance(client._translate(own), client.TransportError)
