"""fedsim provisions its fleet as an operator would: what each robot's job is given."""

from __future__ import annotations

import ipaddress
import tomllib
from pathlib import Path

from cryptography import x509

from fedclient.config import load_robot_config
from fedsim.launch import robot_job
from fedsim.provision import provision
from fedsim.specs import FleetSpec


def test_a_robot_reaching_the_server_over_a_network_gets_its_token_and_the_ca_only(
    tmp_path: Path,
) -> None:
    # Prepare
    spec = FleetSpec(name="x", agents=2, episodes=2, round_every=1)
    # Execute: provision for robots told the server is at 10.0.0.7, then agent-2's job
    fleet = provision(spec, tmp_path, tls_host="10.0.0.7")
    job = robot_job(spec, 1, tmp_path, "10.0.0.7", 4321, fleet)
    # Assert: the job carries its file, its own token and the CA's certificate, nothing else
    # (no other robot's token, no server key); the CA's key is gone
    assert job.inputs == ("configs/agent-2.toml", "server/tokens/agent-2.token",
                          "server/certs/ca.pem")  # fmt: skip
    assert not (tmp_path / "server" / "certs" / "ca.key").exists()
    assert "--tls-cert" in fleet.server_args and "--initial-model" in fleet.server_args
    # the robot's file names them relative to itself and reads as a robot would, over TLS
    config = tmp_path / "configs" / "agent-2.toml"
    server = tomllib.loads(config.read_text())["server"]
    assert server["address"] == "10.0.0.7:4321" and server["tls_ca"] == "../server/certs/ca.pem"
    robot = load_robot_config(config)
    credentials = robot.credentials()
    token = (tmp_path / "server" / "tokens" / "agent-2.token").read_text().strip()
    assert credentials.token == token and credentials.tls_ca is not None
    # the server's certificate is for the address the robots are told
    pem = (tmp_path / "server" / "certs" / "server.pem").read_bytes()
    san = x509.load_pem_x509_certificate(pem).extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    )
    assert san.value.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.0.0.7")]


def test_robots_on_this_machine_get_a_token_and_no_certificates(tmp_path: Path) -> None:
    spec = FleetSpec(name="x", agents=1, episodes=2, round_every=1)
    fleet = provision(spec, tmp_path)
    job = robot_job(spec, 0, tmp_path, "127.0.0.1", 4321, fleet)
    assert job.inputs == ("configs/agent-1.toml", "server/tokens/agent-1.token")
    assert not (tmp_path / "server" / "certs").exists() and "--tls-cert" not in fleet.server_args
    assert "tls_ca" not in tomllib.loads((tmp_path / job.inputs[0]).read_text())["server"]
