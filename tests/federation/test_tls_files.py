"""A broken TLS file is an error naming it when it is read, on every side.

gRPC looks at certificates and keys only at a handshake: a site server or a robot given a
file that is no PEM, or a key that is not its certificate's, used to retry a connection that
could never come up. Now the server, its upstream link and the robot check them at start
(fedrl.pem)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from fedclient.client import ClientCredentials
from fedrl.pem import tls_file_problem
from fedserver.certs import CertPaths, init_ca, issue_robot


@pytest.fixture
def pki(tmp_path: Path) -> tuple[Path, CertPaths, CertPaths, Path]:
    """The fleet's CA, two robots' certificates, and a file that is no PEM."""
    certs = tmp_path / "certs"
    init_ca(certs, ["localhost", "127.0.0.1"])
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    return certs, issue_robot(certs, "robot-1"), issue_robot(certs, "robot-2"), junk


def test_each_kind_of_broken_file_is_named(
    pki: tuple[Path, CertPaths, CertPaths, Path], tmp_path: Path
) -> None:
    certs, one, two, junk = pki
    ca, gone = certs / "ca.pem", tmp_path / "gone.pem"
    assert tls_file_problem(ca=ca, cert=one.cert, key=one.key) is None
    assert tls_file_problem(ca=ca) is None
    server = {"cert": certs / "server.pem", "key": certs / "server.key"}
    assert tls_file_problem(**server, server=True) is None
    assert tls_file_problem(ca=junk) == ("ca", junk, "not a PEM certificate")
    assert tls_file_problem(ca=ca, cert=junk, key=one.key) == (
        "cert", junk, "not a PEM certificate",
    )  # fmt: skip
    assert tls_file_problem(ca=ca, cert=one.cert, key=junk) == (
        "key", junk, "not a PEM private key (or an encrypted one)",
    )  # fmt: skip
    assert tls_file_problem(ca=ca, cert=one.cert, key=two.key) == (
        "key", two.key, f"does not match the certificate {one.cert}",
    )  # fmt: skip
    assert tls_file_problem(ca=gone) == ("ca", gone, "cannot read it: No such file or directory")
    assert tls_file_problem(ca=one.key) == ("ca", one.key, "not a PEM certificate")  # a key


def test_a_site_server_refuses_broken_upstream_files_before_it_starts(
    pki: tuple[Path, CertPaths, CertPaths, Path], tmp_path: Path
) -> None:
    certs, one, two, junk = pki
    token = tmp_path / "site.token"
    token.write_text("a-token\n")
    state = tmp_path / "state"
    base = ["--listen", "127.0.0.1:0", "--state-dir", str(state), "--upstream", "127.0.0.1:9"]
    cases = [
        (["--upstream-tls-ca", junk, "--upstream-token-file", token],
         f"upstream tls_ca {junk}: not a PEM certificate"),
        (["--upstream-tls-ca", certs / "ca.pem", "--upstream-tls-cert", one.cert,
          "--upstream-tls-key", two.key],
         f"upstream tls_key {two.key}: does not match the certificate {one.cert}"),
    ]  # fmt: skip
    for flags, message in cases:
        # (a process with a deadline: a server that took the files would serve on)
        result = subprocess.run(
            [sys.executable, "-m", "fedserver.cli", *base, *map(str, flags)],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert result.stderr.strip() == f"fedserver: error: {message}", result.stderr
    assert not state.exists()


def test_a_robot_refuses_broken_files_when_it_reads_them(
    pki: tuple[Path, CertPaths, CertPaths, Path], tmp_path: Path
) -> None:
    certs, one, two, junk = pki
    with pytest.raises(ValueError, match=rf"^tls_ca {junk}: not a PEM certificate$"):
        ClientCredentials.from_files(tls_ca=junk)
    with pytest.raises(ValueError, match="does not match the certificate"):
        ClientCredentials.from_files(tls_ca=certs / "ca.pem", tls_cert=one.cert, tls_key=two.key)
    good = ClientCredentials.from_files(tls_ca=certs / "ca.pem", tls_cert=one.cert, tls_key=one.key)
    assert good.tls and good.tls_cert == one.cert.read_bytes()
    # fedclient run: a configuration error (exit 2) naming the file, no retries, no traceback
    (tmp_path / "robot.toml").write_text(
        f'[robot]\nid = "robot-1"\nout = "out"\n[server]\naddress = "127.0.0.1:9"\n'
        f'tls_ca = "{junk}"\ntoken_file = "{tmp_path / "t"}"\n[learner]\nburn_in = 64\n'
    )
    (tmp_path / "t").write_text("a-token\n")
    result = subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "run", "--config", "robot.toml"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert f"tls_ca {junk}: not a PEM certificate" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
