"""A virtual CAN bus with a stand-in base of any profile on it and a recorder of every frame,
for the CAN bridge's tests: commands are decoded back into (linear, angular) per profile, so
one test states a safety rule once for every kind of base."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can

from bridges import BridgeStatus
from bridges.real_robot import CanBridge, default_dbc
from bridges.real_robot import agilex as ax
from bridges.real_robot.dbc import decode, load_frames
from bridges.real_robot.sim_agilex import SimAgilexBase
from bridges.real_robot.sim_base import SimCanBase

PERIOD = 0.1
_channels = itertools.count()
COMMAND = load_frames(default_dbc(), "Command", "Pose", "Motion")[0]
CIA402 = {"wheel_radius": 0.1, "track_width": 0.4, "gear_ratio": 10.0, "encoder_resolution": 4096}
"""Bridge options matching the CiA 402 stand-in's defaults."""
CIA402_SCALE = 4096 * 10.0 / (2 * math.pi * 0.1)
"""Counts/s per m/s of a wheel with those options."""


def _dbc_command(msg: can.Message, memo: dict[str, float]) -> tuple[float, float] | None:
    if msg.arbitration_id != COMMAND.frame_id:
        return None
    values = decode(COMMAND, msg.data)
    return values["linear"], values["angular"]


def _agilex_command(msg: can.Message, memo: dict[str, float]) -> tuple[float, float] | None:
    if msg.arbitration_id != ax.MOTION_COMMAND:
        return None
    return ax.decode_motion_state(msg.data)


def _cia402_command(msg: can.Message, memo: dict[str, float]) -> tuple[float, float] | None:
    """RPDO1 of node 1 (left, +1) then node 2 (right, -1): the body twist they make."""
    if msg.arbitration_id not in (0x201, 0x202) or len(msg.data) != 6:
        return None
    target = int.from_bytes(msg.data[2:6], "little", signed=True) / CIA402_SCALE
    if msg.arbitration_id == 0x201:
        memo["left"] = target
        return None
    if "left" not in memo:
        return None
    left, right = memo.pop("left"), -target
    return (left + right) / 2, (right - left) / CIA402["track_width"]


def _cia402_base(bus: Any, **physics: Any) -> Any:
    from bridges.real_robot.sim_cia402 import SimCia402Base

    return SimCia402Base(bus, **physics)


def until(condition: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll ``condition`` every 5 ms until it holds (True) or ``timeout`` seconds pass (False):
    for what another thread (the stand-in's, the bridge's) does in its own time."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@dataclass(frozen=True)
class Kind:
    """One profile: its bridge options, its stand-in, how its commands decode."""

    profile: str
    options: dict[str, Any]
    make_base: Callable[..., Any]
    decode: Callable[[can.Message, dict[str, float]], tuple[float, float] | None]
    odometry_id: int
    """A frame the base sends every tick that carries odometry (for malformed copies)."""


KINDS = {
    "dbc": Kind("dbc", {}, SimCanBase, _dbc_command, 0x201),
    "agilex": Kind("agilex", {}, SimAgilexBase, _agilex_command, ax.ODOMETRY),
    "cia402": Kind("cia402", CIA402, _cia402_base, _cia402_command, 0x181),
}


@dataclass
class Rig:
    kind: Kind
    channel: str
    base: Any
    watcher: Any
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    """(arrival time, linear, angular) of every command on the bus, decoded"""
    frames: list[tuple[float, can.Message]] = field(default_factory=list)
    """(arrival time, frame) of every frame on the bus"""

    def bridge(self, **options: Any) -> CanBridge:
        merged = {"period": PERIOD, **self.kind.options, **options}
        return CanBridge(
            interface="virtual", channel=self.channel, profile=self.kind.profile, **merged
        )

    def since(self, start: float, end: float = math.inf) -> list[tuple[float, float, float]]:
        return [c for c in list(self.commands) if start <= c[0] <= end]

    def frames_since(self, start: float, ids: tuple[int, ...]) -> list[can.Message]:
        return [m for t, m in list(self.frames) if t >= start and m.arbitration_id in ids]

    def first_zero_after(self, start: float, timeout: float = 3.0) -> float:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, v, w in self.since(start):
                if v == 0.0 and w == 0.0:
                    return t
            time.sleep(0.005)
        raise AssertionError("no zero command")

    def inject(self, msg: can.Message) -> None:
        """Put a frame on the bus as another device would."""
        self.watcher.send(msg)


@contextlib.contextmanager
def rig_on(kind: str, **base_options: Any) -> Iterator[Rig]:
    """A virtual bus with ``kind``'s stand-in base (its own timeout off unless given) and a
    frame recorder."""
    spec = KINDS[kind]
    channel = f"fedrl-{kind}-{os.getpid()}-{next(_channels)}"
    base_bus = can.Bus(interface="virtual", channel=channel)
    base_options.setdefault("cmd_timeout", 0.0)
    base_options.setdefault("rate", 100.0)
    base = spec.make_base(base_bus, **base_options).start()
    watcher = can.Bus(interface="virtual", channel=channel)
    rig = Rig(spec, channel, base, watcher)
    stop = threading.Event()

    def record() -> None:
        memo: dict[str, float] = {}
        while not stop.is_set():
            msg = watcher.recv(timeout=0.05)
            if msg is None:
                continue
            now = time.monotonic()
            rig.frames.append((now, msg))
            if not msg.is_error_frame and (twist := spec.decode(msg, memo)) is not None:
                rig.commands.append((now, *twist))

    thread = threading.Thread(target=record, daemon=True)
    thread.start()
    try:
        yield rig
    finally:
        stop.set()
        thread.join(timeout=2)
        base.stop()
        watcher.shutdown()
        base_bus.shutdown()


@contextlib.contextmanager
def stuck_in_a_gap(kind: str) -> Iterator[tuple[Rig, CanBridge, list[BridgeStatus]]]:
    """``kind``'s base, 0.8 m wide, in a 0.9 m gap between a box and the wall, driven into the
    wall, its bridge set up not to turn while it recovers (backing off always ends against the
    box: recovery needs an operator, who has ``operator_wait`` = 20 s); with the bridge's
    status changes from the first step on."""
    with (
        rig_on(kind, layout="default", start=(1.55, 0.8, 0.0), radius=0.4) as rig,
        rig.bridge(
            layout="default", robot_radius=0.4, recovery_turn=0.0, operator_wait=20.0
        ) as bridge,
    ):
        statuses: list[BridgeStatus] = []
        bridge.add_status_listener(statuses.append)
        for _ in range(5):
            bridge.step(0.3, 0.0)  # into the wall
        yield rig, bridge, statuses
