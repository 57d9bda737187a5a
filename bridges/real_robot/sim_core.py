"""What the stand-in CAN bases share: an ideal differential-drive base (``bridges.kinematics``)
advanced at ``rate`` Hz in a thread of its own, stopped by its own command timeout.

A stand-in subclasses :class:`TickingBase`: :meth:`TickingBase._handle` gets every frame the
base receives (on the same thread), :meth:`TickingBase.command` sets the twist the base is
asked for, and :meth:`TickingBase._publish` sends the base's frames after each tick.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from typing import Any

from bridges.kinematics import BaseState, advance
from bridges.layouts import make_layout


class TickingBase:
    """The base on ``bus``; :meth:`start` runs it in a thread, :meth:`stop` ends it."""

    def __init__(
        self,
        bus: Any,
        *,
        rate: float = 50.0,
        arena_size: float = 4.0,
        layout: str = "empty",
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        radius: float = 0.2,
        cmd_timeout: float = 0.5,
        name: str = "sim-can-base",
    ) -> None:
        self.bus, self.rate, self.radius = bus, rate, radius
        self.arena = make_layout(layout, size=arena_size)
        self.cmd_timeout = cmd_timeout
        """A command older than this (seconds) stops the base; 0: never (the base's own
        timeout switched off, as the safety tests need)."""
        self.state = BaseState(*start)
        self.commands = 0
        """Motion commands the base accepted."""
        self._cmd = (0.0, 0.0)
        self._cmd_time = -math.inf
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> TickingBase:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def place(self, x: float, y: float, yaw: float = 0.0) -> None:
        """Put the base at rest at a pose, as an operator carrying the robot would."""
        with self._lock:
            self.state = BaseState(x, y, yaw)

    def command(self, linear: float, angular: float) -> None:
        """A motion command arrived (any thread)."""
        with self._lock:
            self._cmd = (linear, angular)
            self._cmd_time = time.monotonic()
            self.commands += 1

    def _twist(self, now: float) -> tuple[float, float]:
        """What the base drives at now: the last command while it is fresh, else zero."""
        fresh = self.cmd_timeout <= 0 or now - self._cmd_time <= self.cmd_timeout
        return self._cmd if fresh else (0.0, 0.0)

    def _receive(self, timeout: float) -> Any:
        """The next frame for this base within ``timeout`` (``None``: none)."""
        return self.bus.recv(timeout=timeout)

    def _handle(self, msg: Any) -> None:
        """A frame arrived (on the base's thread)."""

    def _publish(self, dt: float) -> None:
        """Send the base's frames after a tick of ``dt`` seconds (on the base's thread)."""

    def _run(self) -> None:
        tick = 1.0 / self.rate
        last = next_tick = time.monotonic()
        while not self._stop.is_set():
            msg = self._receive(max(0.0, next_tick - time.monotonic()))
            if msg is not None:
                self._handle(msg)
            now = time.monotonic()
            if now < next_tick:
                continue
            next_tick += tick
            with self._lock:
                linear, angular = self._twist(now)
                self.state = advance(
                    self.state, linear, angular, now - last, self.arena, self.radius
                )
            self._publish(now - last)
            last = now


def base_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :class:`TickingBase` keywords from a stand-in's parsed command line."""
    return {
        "rate": args.rate,
        "arena_size": args.arena_size,
        "radius": args.radius,
        "cmd_timeout": args.cmd_timeout,
        "layout": args.layout,
        "start": args.start,
    }
