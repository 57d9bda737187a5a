"""fedserver configuration: TOML file, flags that override it, and clear errors."""

from __future__ import annotations

import io
import re
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fedserver.cli import build_parser, config_from_args, main
from fedserver.config import ServerConfig, build_config

ROOT = Path(__file__).resolve().parents[2]


def _toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "server.toml"
    path.write_text(text)
    return path


def test_shipped_example_config_is_valid() -> None:
    cfg = build_config(ROOT / "examples" / "server.toml", {})
    assert cfg.min_clients == 2 and cfg.rounds == 4 and cfg.strategy == "fedavg"
    assert cfg.strategy_params == {"weighted": False}
    assert cfg.state_dir == (ROOT / "state").resolve()  # relative to the file


def test_sync_updates_from_file_and_flag(tmp_path: Path) -> None:
    path = _toml(tmp_path, "[server]\nsync_updates = true\n")
    assert build_config(path, {}).sync_updates is True
    assert config_from_args(build_parser().parse_args([])).sync_updates is False  # group commit
    args = build_parser().parse_args(["--config", str(path), "--no-sync-updates"])
    assert config_from_args(args).sync_updates is False
    args = build_parser().parse_args(["--sync-updates"])
    assert config_from_args(args).sync_updates is True


def test_flags_override_the_file(tmp_path: Path) -> None:
    path = _toml(
        tmp_path,
        '[server]\nrounds = 9\nmin_clients = 3\n[strategy]\nname = "fedavg"\nweighted = true\n',
    )
    args = build_parser().parse_args(
        ["--config", str(path), "--rounds", "2", "-S", "weighted=false", "--listen", "127.0.0.1:0"]
    )
    cfg = config_from_args(args)
    assert cfg.rounds == 2 and cfg.min_clients == 3
    assert cfg.strategy_params == {"weighted": "false"}
    assert cfg.listen == "127.0.0.1:0"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[server]\nround = 3\n", r"unknown key \[server\].round"),
        ("[serve]\n", r"unknown section\(s\) \['serve'\]"),
        ("[server]\nrounds = 0\n", "rounds must be a positive integer"),
        ("[server]\nlisten = 'localhost'\n", "listen must be HOST:PORT"),
        ("[server]\nround_deadline = -1\n", "round_deadline must be a positive number"),
        ("[server]\nlog_format = 'xml'\n", "log_format must be"),
        ("[server]\nsync_updates = 'no'\n", "sync_updates must be true or false"),
        ("[server\n", "invalid TOML"),
    ],
)
def test_bad_files_name_the_problem(tmp_path: Path, text: str, message: str) -> None:
    path = _toml(tmp_path, text)
    with pytest.raises(ValueError, match=message) as info:
        build_config(path, {})
    assert str(path) in str(info.value)


def test_invalid_values_are_rejected_directly() -> None:
    with pytest.raises(ValueError, match="clip_norm must be positive"):
        ServerConfig(clip_norm=0.0)


def _fedserver(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fedserver.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_lists_strategies_and_rejects_bad_parameters(tmp_path: Path) -> None:
    listed = _fedserver("--list-strategies")
    assert listed.returncode == 0 and "fedavg" in listed.stdout and "krum" in listed.stdout
    bad = _fedserver("--strategy", "krum", "-S", "f=-1", "--state-dir", str(tmp_path))
    assert bad.returncode == 2 and "f" in bad.stderr and "error" in bad.stderr
    unknown = _fedserver("--strategy", "nope", "--state-dir", str(tmp_path))
    assert unknown.returncode == 2 and "nope" in unknown.stderr


def test_security_keys_from_file_and_flags(tmp_path: Path) -> None:
    path = _toml(
        tmp_path,
        '[server]\ntls_cert = "certs/s.pem"\ntls_key = "certs/s.key"\nclient_ca = "certs/ca.pem"\n'
        "norm_bound = 5.0\nmax_num_samples = 40000\n"
        "[limits]\nclient_timeout = 60.0\nstream_idle_timeout = 5.0\n",
    )
    cfg = build_config(path, {})
    assert cfg.tls_cert == (tmp_path / "certs" / "s.pem").resolve()  # relative to the file
    assert cfg.client_ca == (tmp_path / "certs" / "ca.pem").resolve()
    assert cfg.auth_mode == "mtls" and cfg.norm_bound == 5.0 and cfg.max_num_samples == 40000
    assert cfg.limits.client_timeout == 60.0 and cfg.limits.stream_idle_timeout == 5.0
    assert cfg.limits.joins_per_identity == 5  # the rest keep their defaults
    args = build_parser().parse_args(
        ["--config", str(path), "--norm-bound", "0", "--auth", "mtls", "--insecure"]
    )
    flagged = config_from_args(args)
    assert flagged.norm_bound == 0 and flagged.insecure
    plain = config_from_args(build_parser().parse_args([]))
    assert plain.auth_mode == "token" and not plain.tls and plain.norm_bound == 3.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[limits]\nclient_timout = 3\n", r"unknown key\(s\) \[limits\]\.client_timout"),
        (
            "[limits]\nclient_timeout = 0\n",
            r"\[limits\]: client_timeout must be a finite number > 0",
        ),
        ("[limits]\njoin_burst = 2.5\n", r"\[limits\]: join_burst must be an integer"),
        ('[server]\ntls_cert = "a.pem"\n', "tls_cert and tls_key go together"),
        ('[server]\nclient_ca = "ca.pem"\n', "client_ca .mTLS. needs tls_cert and tls_key"),
        ('[server]\nauth = "mtls"\n', "auth = 'mtls' needs client_ca"),
        ('[server]\nauth = "ldap"\n', "auth must be one of 'mtls', 'token', 'none'"),
        ("[server]\nnorm_bound = 0.5\n", r"use 0 \(off\) or >= 1"),
        ("[server]\nmax_num_samples = 0\n", "max_num_samples must be a positive integer"),
        ('[server]\nlisten = "0.0.0.0:1"\n', "refusing to listen on 0.0.0.0:1 in plaintext"),
    ],
)
def test_bad_security_settings_are_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_config(_toml(tmp_path, text), {})


def _npy(array: np.ndarray[Any, Any]) -> bytes:
    out = io.BytesIO()
    np.save(out, array)
    return out.getvalue()


def _npz(path: Path, **arrays: object) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


@pytest.mark.parametrize(
    ("make", "reason"),
    [
        (lambda p: p.write_text("not a model\n"), r"not an \.npz file"),
        (lambda p: None, "cannot read it: No such file or directory"),
        (lambda p: _npz(p), "the file holds no arrays"),
        (lambda p: _npz(p, w=np.array([np.nan], np.float32)), "tensor 'w' contains NaN or Inf"),
        (lambda p: _npz(p, w=np.arange(3)), "tensor 'w' has dtype int64"),
        (lambda p: _npz(p, w=np.array([{}], dtype=object)), "array 'w' cannot be read: Object"),
        (lambda p: p.write_bytes(_npy(np.zeros(3, np.float32))), r"a single \.npy array"),
    ],
)
def test_a_bad_initial_model_is_a_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, reason: str
) -> None:
    # a file the server cannot start from: exit 2, naming the option and the reason, before
    # the state directory is created (no traceback, no state left behind)
    model = tmp_path / "init.npz"
    make(model)
    state = tmp_path / "state"
    args = ["--listen", "127.0.0.1:0", "--state-dir", str(state), "--initial-model", str(model)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(
        f"fedserver: error: --initial-model {re.escape(str(model))}: {reason}.*\n", err
    )
    assert not state.exists()


def test_a_bad_initial_model_from_the_file_names_its_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _npz(tmp_path / "init.npz", w=np.array([np.inf], np.float32))
    path = _toml(tmp_path, '[server]\ninitial_model = "init.npz"\n')
    assert main(["--config", str(path), "--state-dir", str(tmp_path / "state")]) == 2
    err = capsys.readouterr().err
    assert f"error: {path}: [server]: initial_model {tmp_path / 'init.npz'}: tensor 'w'" in err
    assert not (tmp_path / "state").exists()


def test_a_metrics_port_in_use_names_the_option(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = _fedserver(
            "--listen", "127.0.0.1:0", "--metrics-port", str(port), "--state-dir", str(tmp_path)
        )
    assert result.returncode == 1, result.stderr
    assert result.stderr == (
        f"fedserver: error: cannot listen on 127.0.0.1:{port} for --metrics-port "
        "(address in use or not available)\n"
    )
