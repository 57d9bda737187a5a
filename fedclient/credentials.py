"""What a robot presents to the server: TLS material and/or a bearer token.

A robot of an mTLS fleet holds the fleet's CA (to check the server), its own certificate and
key (``fedserver certs robot ID``); a robot of a token fleet holds the CA (or nothing on
loopback) and its token (``fedserver robots add ID``). Files are read once, at start.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fedrl.pem import tls_file_problem


@dataclass(frozen=True, kw_only=True, repr=False)
class ClientCredentials:
    """TLS material (PEM bytes) and a token; every field optional."""

    tls_ca: bytes | None = None
    """The CA the server's certificate must be signed by; None: plaintext."""
    tls_cert: bytes | None = None
    """This robot's certificate chain (mTLS), with ``tls_key``."""
    tls_key: bytes | None = None
    tls_server_name: str | None = None
    """Check the server's certificate for this name instead of the address's host."""
    token: str | None = None
    """Sent as ``authorization: Bearer TOKEN`` on every call."""

    def __post_init__(self) -> None:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: give both or neither")
        if self.tls_cert is not None and self.tls_ca is None:
            raise ValueError("a client certificate (mTLS) needs tls_ca, the server's CA")
        if self.token is not None and (not self.token or any(c.isspace() for c in self.token)):
            raise ValueError("the token is empty or contains whitespace")

    @property
    def tls(self) -> bool:
        return self.tls_ca is not None

    def __repr__(self) -> str:  # never print the key or the token
        parts = [f"tls={self.tls}", f"client_cert={self.tls_cert is not None}"]
        parts.append(f"token={'yes' if self.token else 'no'}")
        return f"ClientCredentials({', '.join(parts)})"

    @classmethod
    def from_files(
        cls,
        *,
        tls_ca: Path | None = None,
        tls_cert: Path | None = None,
        tls_key: Path | None = None,
        tls_server_name: str | None = None,
        token_file: Path | None = None,
    ) -> ClientCredentials:
        """Read the named files; errors name the file, and a TLS file that is no PEM (or a
        key that is not the certificate's) is one too, not a connection that never comes up."""
        token = _read(token_file)
        ca, cert, key = _read(tls_ca), _read(tls_cert), _read(tls_key)
        problem = tls_file_problem(ca=tls_ca, cert=tls_cert, key=tls_key)
        if problem is not None:
            role, path, reason = problem
            raise ValueError(f"tls_{role} {path}: {reason}")
        return cls(
            tls_ca=ca,
            tls_cert=cert,
            tls_key=key,
            tls_server_name=tls_server_name,
            token=None if token is None else token.decode().strip(),
        )


def _read(path: Path | None) -> bytes | None:
    if path is None:
        return None
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read credential file: {exc.strerror}") from exc
