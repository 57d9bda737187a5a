"""The allocator tuning of the processes that move models (``fedrl.memory``)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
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


def _python(script: str, **env: str) -> str:
    """What ``script`` prints, run in a fresh interpreter with ``env`` added."""
    return subprocess.run(
        [sys.executable, "-c", script],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout


def _bursts(**env: str) -> tuple[str, int]:
    out = _python(_BURSTS, **env).split()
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


# -- the collector (tune_gc) -------------------------------------------------------------------
_COLLECTOR = """
import gc, json, weakref
from fedrl.memory import tune_gc

default = gc.get_threshold()
held = [[i] for i in range(5_000)]  # what a server holds once set up
applied = tune_gc()
frozen = gc.get_freeze_count()
more = [[i] for i in range(5_000)]
again = tune_gc()

class Node:
    pass

a, b = Node(), Node()
a.other, b.other = b, a  # a cycle, garbage from here on
cycle = weakref.ref(a)
del a, b
filler = [[i] for i in range(50_000)]  # enough new objects for young passes to run by themselves
print(json.dumps({
    "applied": applied, "again": again, "default": default, "threshold": gc.get_threshold(),
    "frozen": frozen, "frozen_after": gc.get_freeze_count(), "cycle_freed": cycle() is None,
}))
"""


def _collector(**env: str) -> dict[str, Any]:
    return dict(json.loads(_python(_COLLECTOR, **env)))


def test_tuning_the_collector_freezes_what_is_held_and_still_frees_later_cycles() -> None:
    from fedrl.memory import GC_THRESHOLDS

    # Execute
    tuned = _collector()
    # Assert: what was held when tuned is frozen out of the passes, once
    assert tuned["applied"] is True and tuned["again"] is True
    assert tuned["frozen"] >= 5_000
    assert tuned["frozen_after"] == tuned["frozen"]  # (the second call froze nothing more)
    assert tuple(tuned["threshold"]) == GC_THRESHOLDS != tuple(tuned["default"])
    # ... and a cycle made later is still freed by the passes that run by themselves
    assert tuned["cycle_freed"] is True


def test_the_collector_tuning_can_be_turned_off() -> None:
    # Execute
    untuned = _collector(FEDRL_GC_TUNING="0")
    # Assert: nothing frozen, the default thresholds
    assert untuned["applied"] is False and untuned["frozen"] == 0
    assert untuned["threshold"] == untuned["default"]
    assert untuned["cycle_freed"] is True


async def test_the_server_tunes_the_collector_once_its_state_is_loaded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fedserver.coordinator import Coordinator

    # Prepare: record each call, and whether the coordinator had started by then
    started: list[bool] = []
    calls: list[bool] = []
    real_start = Coordinator.start

    async def start(self: Coordinator) -> None:
        await real_start(self)
        started.append(True)

    monkeypatch.setattr(Coordinator, "start", start)

    def record() -> bool:
        calls.append(bool(started))
        return True

    monkeypatch.setattr(fedserver.cli, "tune_gc", record)
    args = fedserver.cli.build_parser().parse_args(
        ["--listen", "127.0.0.1:0", "--state-dir", str(tmp_path / "state")]
    )
    config = fedserver.cli.config_from_args(args)
    port_file = tmp_path / "port"
    # Execute: serve until the port file says it is listening
    task = asyncio.create_task(fedserver.cli.run(config, port_file=port_file, args=args))
    try:
        for _ in range(400):
            if port_file.exists() or task.done():
                break
            await asyncio.sleep(0.05)
        # Assert: tuned once, after the state was loaded and before serving
        assert port_file.exists(), "the server did not start"
        assert calls == [True]
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
