"""The allocator tuning of the processes that move models (``fedrl.memory``)."""

from __future__ import annotations

import contextlib
import os
import platform
import subprocess
import sys
from typing import Any

import pytest

import fedclient.cli
import fedserver.cli
import fedsim.robot

# A download's pattern: a few 1 MiB messages alive at once, then all freed, again and again.
_BURSTS = """
import resource
from fedrl.memory import tune_malloc

applied = tune_malloc()
def burst():
    keep = [b"x" * (1 << 20) for _ in range(4)]
    del keep
for _ in range(5):
    burst()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    burst()
print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""

glibc = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)


def _bursts(**env: str) -> tuple[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", _BURSTS],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.split()
    return out[0], int(out[1])


@glibc
def test_a_tuned_process_reuses_freed_messages_instead_of_faulting_them_in() -> None:
    # Execute: the same bursts of 1 MiB blocks, tuned and with the tuning turned off
    tuned = _bursts()
    untuned = _bursts(FEDRL_MALLOC_TUNING="0")
    # Assert: untuned, glibc returns each burst's 4 MiB and faults it in again (50 x ~1,000
    # pages); tuned, the pages are reused
    assert tuned[0] == "True" and untuned[0] == "False"
    assert untuned[1] > 20_000
    assert tuned[1] < 1_000


@pytest.mark.parametrize(
    ("module", "argv"),
    [
        (fedserver.cli, ["--list-strategies"]),
        (fedclient.cli, ["--help"]),
        (fedsim.robot, ["--help"]),
    ],
)
def test_the_commands_that_move_models_tune_the_allocator(
    module: Any, argv: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: record the calls
    calls: list[int] = []

    def record() -> bool:
        calls.append(1)
        return True

    monkeypatch.setattr(module, "tune_malloc", record)
    # Execute
    with contextlib.suppress(SystemExit):  # (--help)
        module.main(argv)
    # Assert
    assert calls == [1]
