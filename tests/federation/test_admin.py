"""``fedserver certs`` and ``fedserver robots``: provisioning as an operator does it."""

from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fedserver.admin import main
from fedserver.auth import Authenticator, CredentialDB
from fedserver.certs import parse_peer_certificate
from fedserver.errors import PermissionDeniedError, UnauthenticatedError


def test_certs_init_and_robot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    certs = tmp_path / "certs"
    assert main(["certs", "init", str(certs), "--host", "server.lan", "--host", "10.0.0.2"]) == 0
    assert main(["certs", "robot", "robot-7", "--dir", str(certs)]) == 0
    assert main(["certs", "robot", "admin", "--dir", str(certs), "--operator"]) == 0
    out = capsys.readouterr()
    # a second init refuses to replace the CA
    assert main(["certs", "init", str(certs)]) == 2
    server = x509.load_pem_x509_certificate((certs / "server.pem").read_bytes())
    names = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    robot = x509.load_pem_x509_certificate((certs / "robots" / "robot-7.pem").read_bytes())
    usage = robot.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert "server.lan" in names.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["10.0.0.2"]
    assert robot.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "robot-7"
    assert list(usage) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    assert robot.issuer == server.issuer
    for key in ("ca.key", "server.key", "robots/robot-7.key"):
        assert stat.S_IMODE((certs / key).stat().st_mode) == 0o600
    operator = parse_peer_certificate((certs / "robots" / "admin.pem").read_bytes())
    assert operator.identity == "admin" and operator.role == "operator"
    assert "--client-ca" in out.err


def test_robots_add_revoke_list(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = str(tmp_path / "state")
    assert main(["robots", "add", "robot-1", "--state-dir", state]) == 0
    token = capsys.readouterr().out.strip()
    token_file = tmp_path / "r2.token"
    assert (
        main(["robots", "add", "robot-2", "--state-dir", state, "--token-file", str(token_file)])
        == 0
    )
    assert main(["robots", "add", "ops", "--state-dir", state, "--operator"]) == 0
    capsys.readouterr()
    auth = Authenticator("token", CredentialDB(Path(state)))
    assert auth.identify(token, None).id == "robot-1"
    assert auth.identify(token_file.read_text().strip(), None).id == "robot-2"
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    assert main(["robots", "revoke", "robot-1", "--state-dir", state]) == 0
    auth.refresh()  # what a running server does twice a second
    with pytest.raises(PermissionDeniedError, match="revoked"):
        auth.identify(token, None)
    assert main(["robots", "list", "--state-dir", state]) == 0
    listing = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split()[1:4] for line in listing[1:]}
    assert rows == {
        "ops": ["operator", "active", "yes"],
        "robot-1": ["robot", "revoked", "no"],
        "robot-2": ["robot", "active", "yes"],
    }
    # adding again rotates the token: the old one is unknown
    assert main(["robots", "add", "robot-2", "--state-dir", state]) == 0
    auth.refresh()
    with pytest.raises(UnauthenticatedError):
        auth.identify(token_file.read_text().strip(), None)
    auth.close()


def test_bad_ids_are_refused_by_the_command(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "fedserver.cli", "robots", "add", "../x", "--state-dir",
         str(tmp_path / "s")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2 and "identity '../x' is invalid" in result.stderr
