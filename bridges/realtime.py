"""What the bridges to real bases share (``ros2``, ``can``): real-time steps over odometry that
arrives on its own thread.

A step sends the command, lets one control period pass on the wall clock (a real robot moves
in real time) and returns the newest odometry received after the command went out; none
within ``step_timeout`` is a :class:`~bridges.BridgeTimeoutError`. A collision is reported when
the bumper was pressed at any moment of the period. Such a base cannot teleport, so ``reset``
raises :class:`~bridges.ResetNotSupportedError` and the navigation task resets only its target.
"""

from __future__ import annotations

import math
import threading
import time
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

from bridges.base import BridgeTimeoutError, RobotBridge, RobotState
from bridges.geometry import Arena
from bridges.layouts import LAYOUTS, make_layout
from bridges.options import check_field_types, require_choice, require_positive


@dataclass(frozen=True, kw_only=True)
class RealtimeConfig:
    """The options every real-time bridge has (its own options dataclass extends this)."""

    period: float = 0.2
    """Control period, wall-clock seconds per ``step``."""
    max_linear: float = 1.0
    """Speed limit of commands, m/s (set it to the base's real limit)."""
    max_angular: float = 3.0
    """Yaw-rate limit of commands, rad/s."""
    step_timeout: float = 1.0
    """Seconds after a period ends that the bridge waits for fresh odometry before failing."""
    robot_radius: float = 0.25
    """Radius of a disc covering the base's footprint, metres."""
    layout: str = ""
    """The site, if it is one of ``bridges.layouts`` (``empty``, ``default``, ``maze``, ...)
    measured in the base's odometry frame, centre at the origin; the task then places targets
    in its free space. Empty: the world is unknown (the task uses an open square)."""
    layout_seed: int = 0
    """Seed of a ``random`` layout."""
    arena_size: float = 4.0
    """Side of the site's square, metres (with ``layout``)."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for key in (
            "period",
            "max_linear",
            "max_angular",
            "step_timeout",
            "robot_radius",
            "arena_size",
        ):
            require_positive(key, getattr(self, key))
        if self.layout:
            require_choice("layout", self.layout, LAYOUTS)


class RealtimeBridge(RobotBridge):
    """Base class: subclasses send commands (:meth:`_send`), turn an odometry sample into a
    state (:meth:`_to_state`), and call :meth:`_odometry_arrived` / :meth:`_note_contact` from
    their receive thread."""

    can_reset = False

    def __init__(self, config: RealtimeConfig) -> None:
        super().__init__(
            period=config.period,
            max_linear=config.max_linear,
            max_angular=config.max_angular,
            step_timeout=config.step_timeout,
        )
        self._radius = config.robot_radius
        self._odom_timeout = config.step_timeout
        self._arena = (
            make_layout(
                config.layout,
                size=config.arena_size,
                seed=config.layout_seed,
                passage=2 * (config.robot_radius + 0.1),
            )
            if config.layout
            else None
        )
        self._cond = threading.Condition()
        self._sample: Any = None
        self._received = -math.inf
        self._touching = False
        self._contact_since_step = False

    @property
    def robot_radius(self) -> float:
        return self._radius

    @property
    def arena(self) -> Arena | None:
        return self._arena

    # -- called by the receive thread ------------------------------------------------------------

    def _odometry_arrived(self, sample: Any) -> None:
        with self._cond:
            self._sample = sample
            self._received = time.monotonic()
            self._cond.notify_all()

    def _note_contact(self, touching: bool) -> None:
        with self._cond:
            self._touching = touching
            self._contact_since_step = self._contact_since_step or touching

    # -- subclass hooks --------------------------------------------------------------------------

    @abstractmethod
    def _send(self, linear: float, angular: float) -> None:
        """Put one velocity command on the wire."""

    @abstractmethod
    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        """The state an odometry sample (what the subclass passed to _odometry_arrived) shows."""

    @abstractmethod
    def _source(self) -> tuple[str, str]:
        """Where odometry should come from, and a hint for when it does not (messages)."""

    # -- RobotBridge hooks -----------------------------------------------------------------------

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        with self._cond:
            self._contact_since_step = self._touching
        sent = time.monotonic()
        self._send(linear, angular)
        time.sleep(max(0.0, sent + self.period - time.monotonic()))
        return self._fresh_state(after=sent, timeout=self._odom_timeout)

    def _read_state(self) -> RobotState:
        state = self._fresh_state(after=-math.inf, timeout=self._odom_timeout)
        if state is None:
            source, hint = self._source()
            raise BridgeTimeoutError(
                f"bridge {self.name!r}: no odometry {source} within {self._odom_timeout} s ({hint})"
            )
        return state

    def _fresh_state(self, *, after: float, timeout: float) -> RobotState | None:
        """The newest odometry received after ``after``, waiting up to ``timeout`` for it."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._sample is None or self._received <= after:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            sample, contact = self._sample, self._contact_since_step
        return self._to_state(sample, contact)
