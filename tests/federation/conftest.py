"""Fixtures: a real fedserver subprocess on 127.0.0.1 (the in-process ``server_factory`` is in
tests/conftest.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fed_helpers import ServerProcess


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[Callable[[list[str]], ServerProcess]]:
    procs: list[ServerProcess] = []

    def factory(args: list[str]) -> ServerProcess:
        p = ServerProcess(args, tmp_path)
        procs.append(p)
        return p

    yield factory
    for p in procs:
        p.kill()
