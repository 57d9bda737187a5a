"""``fedserver certs`` and ``fedserver robots``: provisioning as an operator does it."""

from __future__ import annotations

import sqlite3
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from fedserver.admin import main
from fedserver.auth import Authenticator, CredentialDB, _Snapshot, hash_token
from fedserver.certs import parse_peer_certificate
from fedserver.errors import PermissionDeniedError, UnauthenticatedError
from fedserver.store import StateStore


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


def test_revoking_an_unknown_id_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state = str(tmp_path / "state")
    assert main(["robots", "add", "robot-1", "--state-dir", state]) == 0
    capsys.readouterr()
    assert main(["robots", "revoke", "robot-1", "--state-dir", state]) == 0
    assert "robot-1 revoked" in capsys.readouterr().err
    # a typo (or a certificate-only robot never seen): still recorded, but not a plain "revoked"
    assert main(["robots", "revoke", "robot-9", "--state-dir", state]) == 0
    err = capsys.readouterr().err
    assert "robot-9 was not registered" in err and "recorded as revoked" in err
    assert "robot-9 revoked" not in err
    # a robot the server registered (a certificate's, never `robots add`ed) is known
    store = StateStore(Path(state))
    store.upsert_client("cert-robot", {})
    store.close()
    assert main(["robots", "revoke", "cert-robot", "--state-dir", state]) == 0
    assert "cert-robot revoked" in capsys.readouterr().err
    assert main(["robots", "list", "--state-dir", state]) == 0
    rows = {line.split()[0]: line.split()[2] for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows == {"cert-robot": "revoked", "robot-1": "revoked", "robot-9": "revoked"}


def test_admin_commands_do_not_create_a_mistyped_state_dir(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    typo = tmp_path / "stat"
    for argv in (["robots", "list"], ["robots", "revoke", "robot-1"]):
        assert main([*argv, "--state-dir", str(typo)]) == 2
        err = capsys.readouterr().err
        assert f"error: {typo} is not a state directory" in err
        assert not typo.exists()
    # an existing directory that holds no state is not made one either
    assert main(["robots", "list", "--state-dir", str(tmp_path)]) == 2
    assert not (tmp_path / "state.db").exists()
    # `robots add` creates one: the README's first step, before the server ever ran
    assert main(["robots", "add", "robot-1", "--state-dir", str(typo)]) == 0
    assert main(["robots", "list", "--state-dir", str(typo)]) == 0


class _CountingDB(CredentialDB):
    """A CredentialDB that counts full re-reads."""

    snapshots = 0

    def snapshot(self) -> _Snapshot:
        self.snapshots += 1
        return super().snapshot()


def test_state_commits_do_not_make_the_server_reread_the_credentials(tmp_path: Path) -> None:
    # Setup: a server's authenticator on a state dir with robots; the state store's connection
    state = tmp_path / "state"
    admin = CredentialDB(state)
    tokens = {f"r{i}": admin.add(f"r{i}") for i in range(3)}
    db = _CountingDB(state)
    auth = Authenticator("token", db)
    store = sqlite3.connect(state / "state.db", isolation_level=None)
    store.execute("CREATE TABLE updates (n INTEGER)")
    first = db.snapshots
    # Execute: the store commits, again and again, between refreshes
    for n in range(5):
        store.execute("INSERT INTO updates VALUES (?)", (n,))
        auth.refresh()
    # Verify: no re-read, and the credentials still work
    assert db.snapshots == first
    assert auth.identify(tokens["r1"], None).id == "r1"
    # Execute: every kind of change to the credential tables, by other connections
    admin.revoke("r0")  # an UPDATE of identities
    auth.refresh()
    with pytest.raises(PermissionDeniedError, match="revoked"):
        auth.identify(tokens["r0"], None)
    store.execute("DELETE FROM tokens WHERE identity = 'r1'")  # a DELETE of tokens
    auth.refresh()
    with pytest.raises(UnauthenticatedError):
        auth.identify(tokens["r1"], None)
    new = admin.add("r9")  # INSERTs
    auth.refresh()
    # Verify: each change was seen, each with one re-read
    assert auth.identify(new, None).id == "r9"
    assert db.snapshots == first + 3
    for c in (store, admin, auth):
        c.close()


def test_a_state_dir_from_before_the_change_counter_is_upgraded(tmp_path: Path) -> None:
    # Setup: credential tables as earlier versions made them, with no counter nor triggers
    state = tmp_path / "state"
    state.mkdir()
    old = sqlite3.connect(state / "state.db", isolation_level=None)
    old.executescript(
        "CREATE TABLE identities (identity TEXT PRIMARY KEY, role TEXT NOT NULL, "
        "created REAL NOT NULL, revoked REAL);"
        "CREATE TABLE tokens (token_hash TEXT PRIMARY KEY, identity TEXT NOT NULL, "
        "created REAL NOT NULL);"
    )
    token = "fedrl_old-token"
    old.execute("INSERT INTO identities VALUES ('r1', 'robot', 1.0, NULL)")
    old.execute("INSERT INTO tokens VALUES (?, 'r1', 1.0)", (hash_token(token),))
    # Execute: a server opens it; a revocation comes through a plain UPDATE afterwards
    auth = Authenticator("token", CredentialDB(state))
    assert auth.identify(token, None).id == "r1"
    old.execute("UPDATE identities SET revoked = 2.0 WHERE identity = 'r1'")
    auth.refresh()
    # Verify: the upgraded database told the server
    with pytest.raises(PermissionDeniedError, match="revoked"):
        auth.identify(token, None)
    old.close()
    auth.close()


def test_a_lost_change_counter_falls_back_to_rereading(tmp_path: Path) -> None:
    # Setup: a server's authenticator; someone deletes the counter's row by hand
    state = tmp_path / "state"
    admin = CredentialDB(state)
    token = admin.add("r1")
    auth = Authenticator("token", CredentialDB(state))
    admin._db.execute("DELETE FROM credential_changes")
    # Execute: a revocation
    admin.revoke("r1")
    auth.refresh()
    # Verify: still seen (every refresh re-reads while the counter is missing)
    with pytest.raises(PermissionDeniedError, match="revoked"):
        auth.identify(token, None)
    admin.close()
    auth.close()
