"""TLS files checked when they are read, so that a broken one is an error naming it.

gRPC takes certificates and keys as bytes and looks at them only at the first handshake: a
file that is no PEM, or a key that is not the certificate's, showed up as a connection that
never came up (a robot or a site server retrying an ``UNAVAILABLE`` server) or, on the
server, as a port gRPC "could not bind". The server, its site link to an upstream and the
robot check their files with :func:`tls_file_problem` at start instead.
"""

from __future__ import annotations

import ssl
from pathlib import Path
from typing import Literal

Role = Literal["ca", "cert", "key"]
"""Which file is wrong: the CA to check the peer with, this side's certificate, its key."""


def tls_file_problem(
    *,
    ca: Path | None = None,
    cert: Path | None = None,
    key: Path | None = None,
    server: bool = False,
) -> tuple[Role, Path, str] | None:
    """The first problem of the named TLS files, as ``(role, path, reason)``, or None.

    Each file must be readable; ``ca`` and ``cert`` must hold at least one PEM certificate
    (every one of them parsed); ``key`` must be an unencrypted PEM private key, and the key of
    ``cert`` (``server``: for a server's certificate, else a client's). ``cert`` and ``key``
    are checked only together."""
    texts: dict[Role, bytes] = {}
    files: tuple[tuple[Role, Path | None], ...] = (("ca", ca), ("cert", cert), ("key", key))
    for role, path in files:
        if path is None:
            continue
        try:
            texts[role] = path.read_bytes()
        except OSError as exc:
            return role, path, f"cannot read it: {exc.strerror or exc}"
    for role, path in (files[1], files[0]):
        if path is not None:
            try:  # (parses every PEM certificate of the text; refuses one without any)
                ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_verify_locations(
                    cadata=texts[role].decode("latin-1")
                )
            except ssl.SSLError:
                return role, path, "not a PEM certificate"
    if cert is None or key is None:
        return None
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER if server else ssl.PROTOCOL_TLS_CLIENT)
    try:  # (a password callback: an encrypted key fails here rather than prompting)
        context.load_cert_chain(cert, key, password=lambda: b"")
    except ssl.SSLError as exc:
        if exc.reason == "KEY_VALUES_MISMATCH":
            return "key", key, f"does not match the certificate {cert}"
        return "key", key, "not a PEM private key (or an encrypted one)"
    except OSError as exc:  # (changed since it was read just now)
        return "key", key, f"cannot read it: {exc.strerror or exc}"
    return None
