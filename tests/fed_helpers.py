"""Helpers shared by the tests: small models and a server process (the in-process
server, LiveServer, is in tests/live_server.py, shared with the client tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from live_server import FAST_RETRY, LiveServer

from fedserver import process

__all__ = ["FAST_RETRY", "LiveServer", "Model", "ServerProcess", "make_model"]

Model = dict[str, np.ndarray]


def make_model(seed: int = 0, scale: float = 1.0) -> Model:
    """A small two-layer model with deterministic float32 values."""
    rng = np.random.default_rng(seed)
    return {
        "fc1.weight": (rng.standard_normal((8, 4)) * scale).astype(np.float32),
        "fc1.bias": (rng.standard_normal(8) * scale).astype(np.float32),
        "fc2.weight": (rng.standard_normal((3, 8)) * scale).astype(np.float32),
    }


class ServerProcess(process.ServerProcess):
    """``fedserver`` run as a real subprocess in ``workdir`` (for SIGKILL / restart tests)."""

    def __init__(self, args: list[str], workdir: Path) -> None:
        super().__init__(args, log=workdir / "server.log", port_file=workdir / "port", cwd=workdir)
