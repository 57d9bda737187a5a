"""Property-based fuzzing (hypothesis) of every RPC against a real server: random, truncated,
reordered, oversized chunks and headers, random ids, maps and numbers. Whatever arrives, the
server answers with a deliberate status (never UNKNOWN or INTERNAL, which would mean a
handler raised), keeps serving, and its global model never changes.

The server runs on an event loop of its own thread, so the examples are plain synchronous
gRPC calls (hypothesis drives synchronous tests best)."""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from fed_helpers import Model, make_model
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from live_server import LiveServer

from fedrl.codec import iter_chunks, prepare
from fedrl.v1 import federation_pb2 as pb
from fedrl.v1 import federation_pb2_grpc as pb_grpc
from fedrl.wire import meta_to_pb
from fedserver.config import Limits, ServerConfig

FORBIDDEN = {grpc.StatusCode.UNKNOWN, grpc.StatusCode.INTERNAL}
INT64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
UINT64 = st.integers(min_value=0, max_value=2**64 - 1)
FUZZ_SETTINGS = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


class ThreadedServer:
    """A LiveServer on its own event loop thread, at version 0, robot "fuzz" provisioned (and
    fresh robots on demand)."""

    def __init__(self, state_dir: Path, model: Model) -> None:
        limits = Limits(joins_per_identity=10**6, join_burst=10**6, identity_join_interval=1e-6)
        config = ServerConfig(
            listen="127.0.0.1:0",
            state_dir=state_dir,
            rounds=3,
            min_clients=10**6,  # no round ever closes: accepted fuzz updates change nothing
            max_wait=0.05,
            max_upload_bytes=1 << 16,
            limits=limits,
        )
        self.model = model
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self.srv = LiveServer(config)
        self.run(self.srv.start())
        self.run(self.srv.publish_initial(model))
        self.token = self.srv.token("fuzz")
        self._robots = 0
        self.channel = grpc.insecure_channel(self.srv.target)
        self.stub = pb_grpc.FederationStub(self.channel)  # type: ignore[no-untyped-call]

    def run(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=30)

    def close(self) -> None:
        self.channel.close()
        self.run(self.srv.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=10)
        self.loop.close()

    def metadata(self, which: str) -> tuple[tuple[str, str], ...] | None:
        return {
            "valid": (("authorization", f"Bearer {self.token}"),),
            "none": None,
            "garbage": (("authorization", "Bearer fedrl_not-a-token"),),
            "basic": (("authorization", "Basic dXNlcjpwYXNz"),),
        }[which]

    def fresh_robot(self) -> tuple[tuple[str, str], ...]:
        """The metadata of a new registered robot: uploads get past the registry, and past
        "already submitted" (each robot's first update of the round is accepted)."""
        self._robots += 1
        token = self.srv.token(f"fuzz-{self._robots}")
        metadata = (("authorization", f"Bearer {token}"),)
        self.stub.Join(pb.JoinRequest(), timeout=10, metadata=metadata)
        return metadata

    def check_untouched(self) -> None:
        status = self.srv.coordinator.status()
        assert status.global_version == 0
        for name, array in self.srv.store.load_model(0).items():
            np.testing.assert_array_equal(array, self.model[name])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    threaded = ThreadedServer(tmp_path_factory.mktemp("fuzz") / "state", make_model(0))
    yield threaded
    threaded.close()


def _code(fn: Any, *args: Any, **kwargs: Any) -> grpc.StatusCode:
    try:
        result = fn(*args, timeout=10, **kwargs)
        if hasattr(result, "__iter__") and not hasattr(result, "ListFields"):
            for _ in result:  # a server stream
                pass
    except grpc.RpcError as exc:
        assert "internal server error" not in (exc.details() or "")
        return exc.code()
    return grpc.StatusCode.OK


# -- strategies ----------------------------------------------------------------------------
ids = st.one_of(st.just("fuzz"), st.just(""), st.just("robot-x"), st.text(max_size=150))
text_maps = st.dictionaries(st.text(max_size=80), st.text(max_size=300), max_size=70)
credentials = st.sampled_from(["valid", "valid", "valid", "none", "garbage", "basic"])
dtypes = st.one_of(
    st.sampled_from(["<f4", "<f8", "<i8", "|u1", "|b1", ">f4", "<f2", "<U3", "O", "V8", ""]),
    st.text(max_size=8),
)
shapes = st.lists(
    st.one_of(st.integers(min_value=-3, max_value=16), st.sampled_from([2**31, 2**62, 2**63 - 1])),
    max_size=40,
)
specs = st.builds(pb.TensorSpec, name=st.text(max_size=20), dtype=dtypes, shape=shapes)
random_payloads = st.builds(
    pb.Payload,
    tensors=st.lists(specs, max_size=6),
    total_bytes=UINT64,
    checksum=st.binary(max_size=20),
    checksum_algorithm=st.sampled_from(["xxh3-128", "", "sha256"]),
)
_MODEL_META = meta_to_pb(prepare(make_model(0))[0])


@st.composite
def near_payloads(draw: st.DrawFn) -> pb.Payload:
    """The global model's description with one field broken (or none)."""
    payload = pb.Payload()
    payload.CopyFrom(_MODEL_META)
    broken = draw(st.sampled_from(["none", "bytes", "checksum", "shape", "dtype", "drop"]))
    if broken == "bytes":
        payload.total_bytes = draw(UINT64)
    elif broken == "checksum":
        payload.checksum = draw(st.binary(max_size=20))
    elif broken == "shape":
        payload.tensors[draw(st.integers(0, 2))].shape[:] = draw(shapes)
    elif broken == "dtype":
        payload.tensors[draw(st.integers(0, 2))].dtype = draw(dtypes)
    elif broken == "drop":
        del payload.tensors[draw(st.integers(0, 2))]
    return payload


headers = st.builds(
    pb.UpdateHeader,
    client_id=st.one_of(st.just(""), ids),
    update_id=st.one_of(st.uuids().map(lambda u: u.hex), st.text(max_size=140)),
    kind=st.sampled_from([1, 1, 0, 2, 7]),
    base_version=st.one_of(st.just(0), st.integers(-2, 2), INT64),
    num_samples=st.one_of(st.integers(1, 100), UINT64),
    metrics=st.dictionaries(st.text(max_size=70), st.floats(), max_size=70),
    payload=st.one_of(near_payloads(), random_payloads),
)
data = st.one_of(
    st.binary(max_size=300),
    st.sampled_from([1 << 16, (2 << 20) + 1]).map(bytes),  # a big chunk; one over the limit
)
chunks = st.one_of(
    headers.map(lambda h: pb.UpdateChunk(header=h)),
    data.map(lambda d: pb.UpdateChunk(data=d)),
    st.just(pb.UpdateChunk()),
)


def _valid_upload(model: Model, update_id: str) -> list[pb.UpdateChunk]:
    meta, views = prepare({k: v + np.float32(1) for k, v in model.items()})
    header = pb.UpdateHeader(
        client_id="",  # (the caller itself)
        update_id=update_id,
        kind=pb.UPDATE_KIND_TRAINED,
        base_version=0,
        num_samples=1,
        payload=meta_to_pb(meta),
    )
    return [pb.UpdateChunk(header=header)] + [
        pb.UpdateChunk(data=c) for c in iter_chunks(views, 32)
    ]


@st.composite
def mutated_uploads(draw: st.DrawFn, model: Model) -> list[pb.UpdateChunk]:
    """A correct upload, then broken: truncated, reordered, a chunk flipped or repeated, a
    second header, or an extra chunk."""
    messages = _valid_upload(model, draw(st.uuids()).hex)
    for _ in range(draw(st.integers(1, 3))):
        if not messages:
            break
        kind = draw(st.sampled_from(["truncate", "swap", "flip", "repeat", "header", "extra"]))
        i = draw(st.integers(0, len(messages) - 1))
        j = draw(st.integers(0, len(messages) - 1))
        if kind == "truncate":
            messages = messages[:i]
        elif kind == "swap":
            messages[i], messages[j] = messages[j], messages[i]
        elif kind == "flip" and messages[i].WhichOneof("kind") == "data":
            raw = bytearray(messages[i].data)
            raw[j % len(raw)] ^= 0x40
            messages[i] = pb.UpdateChunk(data=bytes(raw))
        elif kind == "repeat":
            messages.insert(i, messages[j])
        elif kind == "header":
            messages.insert(i, messages[0])
        else:
            messages.append(pb.UpdateChunk(data=draw(st.binary(min_size=1, max_size=64))))
    return messages


# -- the properties ------------------------------------------------------------------------
@FUZZ_SETTINGS
@given(stream=st.lists(chunks, max_size=8), who=credentials)
def test_random_upload_streams(server: ThreadedServer, stream: list[Any], who: str) -> None:
    metadata = server.fresh_robot() if who == "valid" else server.metadata(who)
    code = _code(server.stub.UploadUpdate, iter(stream), metadata=metadata)
    assert code not in FORBIDDEN
    server.check_untouched()


@FUZZ_SETTINGS
@given(data=st.data())
def test_broken_correct_uploads(server: ThreadedServer, data: st.DataObject) -> None:
    stream = data.draw(mutated_uploads(server.model))
    code = _code(server.stub.UploadUpdate, iter(stream), metadata=server.fresh_robot())
    assert code not in FORBIDDEN
    server.check_untouched()


@FUZZ_SETTINGS
@given(client_id=ids, capabilities=text_maps, who=credentials)
def test_random_joins(server: ThreadedServer, client_id: str, capabilities: Any, who: str) -> None:
    request = pb.JoinRequest(client_id=client_id, capabilities=capabilities)
    assert _code(server.stub.Join, request, metadata=server.metadata(who)) not in FORBIDDEN
    server.check_untouched()


@FUZZ_SETTINGS
@given(
    client_id=ids,
    after=st.one_of(st.integers(-2, 2), INT64),
    wait=st.floats(allow_nan=True, allow_infinity=True),
    who=credentials,
)
def test_random_downloads(
    server: ThreadedServer, client_id: str, after: int, wait: float, who: str
) -> None:
    request = pb.DownloadRequest(client_id=client_id, after_version=after, wait_seconds=wait)
    code = _code(server.stub.DownloadModel, request, metadata=server.metadata(who))
    assert code not in FORBIDDEN
    if who == "valid" and client_id in ("", "fuzz") and math.isfinite(wait):
        assert code == grpc.StatusCode.OK
    server.check_untouched()


@FUZZ_SETTINGS
@given(client_id=ids, reason=st.text(max_size=400), who=credentials, leave=st.booleans())
def test_random_status_and_leave_calls(
    server: ThreadedServer, client_id: str, reason: str, who: str, leave: bool
) -> None:
    if leave:
        request: Any = pb.LeaveRequest(client_id=client_id, reason=reason)
        code = _code(server.stub.Leave, request, metadata=server.metadata(who))
    else:
        request = pb.StatusRequest(client_id=client_id)
        code = _code(server.stub.GetStatus, request, metadata=server.metadata(who))
    assert code not in FORBIDDEN
    server.check_untouched()


def test_the_server_still_serves_after_the_fuzzing(server: ThreadedServer) -> None:
    request = pb.DownloadRequest(client_id="fuzz", after_version=-1)
    chunks_received = list(
        server.stub.DownloadModel(request, timeout=10, metadata=server.metadata("valid"))
    )
    assert chunks_received[0].header.version == 0
    server.check_untouched()
