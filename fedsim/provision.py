"""fedsim provisions each federated run's fleet as an operator would (SECURITY.md).

In the run directory's ``server/``: a token per robot (``tokens/<id>.token``, mode 0600,
issued in the server's state database before it starts), the initial model (``init.npz``,
written by ``fedclient init-model`` from the first robot's file; the server loads it with
``--initial-model``) and, when the robots reach the server over a network (the Ray backend),
a private CA and a server certificate for the address they are told (``certs/``): the
server then speaks TLS and every robot checks its certificate against ``certs/ca.pem``. The
CA's key is deleted once the server's certificate is signed: nothing else is ever issued.

Each robot gets its ``[server]`` credential keys, paths relative to its file in ``configs/``,
and the list of files it must have wherever it runs (its token, the CA's certificate):
another robot's token never leaves fedsim's machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from fedsim.backends.processes import CHILD_ENV
from fedsim.specs import FleetSpec, robot_toml

CONFIGS_TO_RUN_DIR = ".."
"""The run directory as a robot file in ``configs/`` names it."""


@dataclass(frozen=True, kw_only=True)
class Provisioned:
    """What a federated run's server and robots are given."""

    server_args: tuple[str, ...]
    """fedserver options: the initial model, with TLS the certificate and its key."""
    credentials: dict[str, dict[str, str]]
    """Per agent: its ``[server]`` credential keys (relative to ``configs/``)."""
    files: dict[str, tuple[str, ...]]
    """Per agent: the credential files it reads (relative to the run directory)."""


def provision(spec: FleetSpec, out: Path, tls_host: str | None = None) -> Provisioned:
    """Provision ``spec``'s run in ``out``: tokens, the initial model and, with ``tls_host``
    (the address the robots are told), a certificate for it (the module docstring)."""
    shared: dict[str, str] = {}
    args = ["--initial-model", str(_initial_model(spec, out))]
    if tls_host is not None:
        certs = _certificates(out / "server" / "certs", tls_host)
        args += ["--tls-cert", str(certs / "server.pem"), "--tls-key", str(certs / "server.key")]
        shared["tls_ca"] = "server/certs/ca.pem"
    tokens = _tokens(spec, out)
    files = {aid: (tokens[aid], *shared.values()) for aid in spec.agent_ids()}
    credentials = {
        aid: {
            key: f"{CONFIGS_TO_RUN_DIR}/{rel}"
            for key, rel in {"token_file": tokens[aid], **shared}.items()
        }
        for aid in spec.agent_ids()
    }
    return Provisioned(server_args=tuple(args), credentials=credentials, files=files)


def _tokens(spec: FleetSpec, out: Path) -> dict[str, str]:
    """A token file per agent (mode 0600), each relative to ``out``."""
    from fedserver.auth import CredentialDB

    (out / "server" / "tokens").mkdir(parents=True, exist_ok=True)
    db = CredentialDB(out / "server" / "state")
    try:
        files = {}
        for aid in spec.agent_ids():
            files[aid] = f"server/tokens/{aid}.token"
            fd = os.open(out / files[aid], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as fh:
                fh.write(db.add(aid) + "\n")
    finally:
        db.close()
    return files


def _initial_model(spec: FleetSpec, out: Path) -> Path:
    """``server/init.npz``: the network the robots' learner starts from."""
    server = out / "server"
    config, init = server / "init-model.toml", server / "init.npz"
    # the learner's network depends on the task only: a ros2 fleet's is built on the sim
    sim = (
        spec
        if spec.bridge_type == "sim"
        else replace(spec, bridge_type="sim", bridge={}, standin={})
    )
    server.mkdir(parents=True, exist_ok=True)
    config.write_text(robot_toml(sim, 0, out, 0))
    result = subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "init-model", "--config", str(config), "--out",
         str(init)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, **CHILD_ENV},
    )  # fmt: skip
    if result.returncode != 0:
        raise _init_model_error(result.returncode, result.stderr, config)
    return init


_FLAGS = {"[task]": "--task", "[learner]": "--learner", "[bridge]": "--bridge"}
"""The robot file's sections as the fedsim options that fill them."""


def _init_model_error(code: int, stderr: str, config: Path) -> Exception:
    """``fedclient init-model``'s failure as fedsim reports it: its message, the section of
    the robot file fedsim wrote named as the option it came from (``--learner: unknown
    option 'gama'``); a bad option (its exit status 2) is a ``ValueError`` (fedsim's usage
    error), anything else a ``RuntimeError``."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    marker = "fedclient: error: "
    errors = [line.partition(marker)[2] for line in lines if marker in line]
    message = errors[-1] if errors else (lines[-1] if lines else f"exit status {code}")
    message = message.removeprefix(f"{config}: ")
    for section, flag in _FLAGS.items():
        if message.startswith(section):
            message = flag + message.removeprefix(section)
            break
    else:
        message = f"the robots' options: {message}"
    if code == 2:
        return ValueError(message)
    return RuntimeError(f"fedclient init-model failed ({message}); its file: {config}")


def _certificates(directory: Path, host: str) -> Path:
    """A CA and a server certificate for ``host`` in ``directory``; the CA's key removed."""
    from fedserver.certs import init_ca

    init_ca(directory, [host], force=True)
    (directory / "ca.key").unlink()
    return directory
