"""Every gRPC channel argument this package passes is one gRPC knows.

gRPC ignores an argument it does not know, silently. The server once passed its ping limit
as ``grpc.http2.min_recv_ping_interval_without_data_ms`` (gRPC's is
``grpc.http2.min_ping_interval_without_data_ms``), so gRPC's default of 5 minutes applied
and robots' keepalive pings ended their long-polls (tests/federation/test_keepalive.py).
gRPC Python has no list of the arguments; its core library holds each name as a string."""

from __future__ import annotations

from pathlib import Path

import grpc._cython.cygrpc as cygrpc

from fedrl.wire import client_channel_options
from fedserver.config import ServerConfig
from fedserver.transport import server_options

TLS_ONLY = ["grpc.ssl_target_name_override"]
"""Passed by a robot (and a site) only to a TLS server whose name it overrides."""


def _core_strings() -> bytes:
    return Path(cygrpc.__file__).read_bytes()


def test_the_server_and_client_channel_arguments_are_known_to_grpc(tmp_path: Path) -> None:
    # Prepare: the server's options (the default fixes the upload window, two options of
    # its own) and a robot's channel options
    config = ServerConfig(state_dir=tmp_path)
    assert config.limits.upload_window_mb > 0
    names = [k for k, _ in server_options(config)]
    names += [k for k, _ in client_channel_options(30.0, 5.0)] + TLS_ONLY
    # Execute
    core = _core_strings()
    unknown = [n for n in names if n.encode() + b"\x00" not in core]
    # Assert: every one is there; the misspelt name of old is not
    assert len(names) > 20
    assert unknown == []
    assert b"grpc.http2.min_recv_ping_interval_without_data_ms\x00" not in core
