"""Provisioning of a fleet's TLS identities: a private CA, the server's certificate, one
certificate per robot (``fedserver certs init DIR`` / ``fedserver certs robot ID``).

Layout of a certificate directory::

    ca.pem  ca.key              the fleet's certificate authority (keep ca.key offline)
    server.pem  server.key      the server's certificate (SANs: the --host names and IPs)
    robots/<id>.pem  <id>.key   one client certificate per robot; its subject CN is the
                                robot's identity at the server, its OU its role

Keys are ECDSA P-256 (fast handshakes, small certificates), written with mode 0600. A robot
certificate's ``notBefore`` is the moment it was issued: ``fedserver robots revoke ID`` refuses
every certificate of ``ID`` issued before the revocation, so a robot is re-admitted by issuing
it a new certificate, never by un-revoking a stolen one.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fedserver.auth import ROLES, PeerCertificate, check_identity

_CA_DAYS = 3650
_SERVER_DAYS = 825
_ROBOT_DAYS = 825
_CLOCK_SKEW = dt.timedelta(days=1)
"""The server certificate is valid from a day before it is made: robots with a lagging clock
must not refuse it. Robot certificates are not backdated (see the module docstring)."""


@dataclass(frozen=True)
class CertPaths:
    cert: Path
    key: Path


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(microsecond=0)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _name(common_name: str, unit: str | None = None) -> x509.Name:
    attrs = [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fedrl fleet")]
    if unit is not None:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, unit))
    attrs.append(x509.NameAttribute(NameOID.COMMON_NAME, common_name))
    return x509.Name(attrs)


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def default_hosts() -> list[str]:
    """Names the server certificate covers unless told otherwise."""
    return ["localhost", "127.0.0.1", "::1", socket.gethostname()]


def _load_ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    cert_path, key_path = directory / "ca.pem", directory / "ca.key"
    if not cert_path.exists() or not key_path.exists():
        raise ValueError(f"{directory}: no CA here (ca.pem, ca.key); run: fedserver certs init")
    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{key_path}: not an EC private key")
    return cert, key


def _issue(
    subject: x509.Name,
    key: ec.EllipticCurvePrivateKey,
    ca: tuple[x509.Certificate, ec.EllipticCurvePrivateKey],
    *,
    not_before: dt.datetime,
    days: int,
    usage: x509.ObjectIdentifier,
    san: x509.SubjectAlternativeName | None = None,
) -> x509.Certificate:
    ca_cert, ca_key = ca
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(_now() + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
    )
    if san is not None:
        builder = builder.add_extension(san, critical=False)
    return builder.sign(ca_key, hashes.SHA256())


def init_ca(directory: Path, hosts: Sequence[str], *, force: bool = False) -> list[Path]:
    """Create the CA and the server certificate in ``directory``; returns the files written."""
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / "ca.key").exists() and not force:
        raise ValueError(
            f"{directory}: a CA exists already (ca.key); delete the directory or pass --force "
            "(every certificate it issued then stops working)"
        )
    if not hosts:
        raise ValueError("the server certificate needs at least one --host")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(_name("fedrl fleet CA"))
        .issuer_name(_name("fedrl fleet CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW)
        .not_valid_after(now + dt.timedelta(days=_CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    server_key = ec.generate_private_key(ec.SECP256R1())
    server_cert = _issue(
        _name(hosts[0], "server"),
        server_key,
        (ca_cert, ca_key),
        not_before=now - _CLOCK_SKEW,
        days=_SERVER_DAYS,
        usage=ExtendedKeyUsageOID.SERVER_AUTH,
        san=_san(hosts),
    )
    _write_key(directory / "ca.key", ca_key)
    _write_cert(directory / "ca.pem", ca_cert)
    _write_key(directory / "server.key", server_key)
    _write_cert(directory / "server.pem", server_cert)
    return [directory / n for n in ("ca.pem", "ca.key", "server.pem", "server.key")]


def issue_robot(directory: Path, identity: str, *, role: str = "robot") -> CertPaths:
    """Issue ``robots/<identity>.pem`` / ``.key``, signed by the CA in ``directory``."""
    check_identity(identity)
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    ca = _load_ca(directory)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = _issue(
        _name(identity, role),
        key,
        ca,
        not_before=_now(),
        days=_ROBOT_DAYS,
        usage=ExtendedKeyUsageOID.CLIENT_AUTH,
    )
    out = directory / "robots"
    out.mkdir(exist_ok=True)
    paths = CertPaths(out / f"{identity}.pem", out / f"{identity}.key")
    _write_key(paths.key, key)
    _write_cert(paths.cert, cert)
    return paths


def parse_peer_certificate(pem: bytes) -> PeerCertificate:
    """Identity (subject CN), role (subject OU) and issue time of a client certificate."""
    cert = x509.load_pem_x509_certificate(pem)
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if len(cns) != 1:
        raise ValueError("the client certificate must have exactly one subject CN")
    units = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    role = str(units[0].value) if units else "robot"
    return PeerCertificate(
        identity=str(cns[0].value),
        role=role if role in ROLES else "robot",
        not_before=cert.not_valid_before_utc.timestamp(),
    )
