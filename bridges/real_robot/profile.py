"""What a CAN profile is: how one kind of base is driven, as a small object the CAN bridge runs.

A profile knows a base's frames and sequences and nothing of safety: the bridge
(:class:`~bridges.real_robot.CanBridge`, on :mod:`bridges.realtime`) owns the command stream,
the timeouts and the stops, and calls the profile for

* :meth:`Profile.start` once the bus is open (an enable sequence, a mode to select) and
  :meth:`Profile.stop` after the last zero command (a disable sequence), or after a start that
  raised;
* :meth:`Profile.command`: the frames that put one velocity command on the wire, sent by the
  bridge at ``command_rate`` (at least :attr:`Profile.min_rate`, :attr:`Profile.default_rate`
  unless configured);
* :meth:`Profile.on_frame` for every frame received (on the receive thread): it reports what
  the base says through its :class:`Link` (odometry, bumper, emergency stop, faults) and
  raises :class:`MalformedFrame` for a frame it cannot use, which the bridge counts and logs;
* :meth:`Profile.supervise` every few milliseconds (heartbeats that stop coming) and
  :meth:`Profile.stale` (feedback other than odometry that is missing: the bridge then stops
  the base and interrupts the episode, as for stale odometry).

Profiles: ``dbc`` (:mod:`~bridges.real_robot.dbc`), ``agilex``
(:mod:`~bridges.real_robot.agilex`), ``cia402`` (:mod:`~bridges.real_robot.cia402`).
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import can


class MalformedFrame(ValueError):
    """A frame a profile cannot use (wrong length, unknown value, a counter out of order)."""


@dataclass(frozen=True, kw_only=True, slots=True)
class Odometry:
    """One odometry sample: pose in the odometry frame, body-frame twist, when it was measured."""

    x: float
    y: float
    yaw: float
    linear: float
    angular: float
    stamp: float
    """Seconds (the bus's receive timestamp of the frame that completed the sample)."""


@dataclass(frozen=True, kw_only=True)
class Link:
    """What a profile may do to the bridge that runs it (any thread may call these)."""

    send: Callable[[can.Message], None]
    """Put a frame on the bus (raises ``can.CanError`` when it cannot)."""
    odometry: Callable[[Odometry], None]
    """A new odometry sample arrived."""
    contact: Callable[[bool], None]
    """The bumper is pressed (True) or released."""
    estop: Callable[[bool], None]
    """The base's emergency stop is engaged (True) or released."""
    fault: Callable[[str], None]
    """The base reports a fault that needs a person: the bridge stops the base and fails."""


@dataclass(frozen=True, kw_only=True)
class ProfileOptions:
    """Base class of a profile's options (the keys of ``[bridge]`` only that profile has)."""


class Profile(ABC):
    """One kind of base; subclasses set the class attributes and implement the hooks."""

    name: ClassVar[str]
    options: ClassVar[type[ProfileOptions]]
    """The dataclass of this profile's own ``[bridge]`` keys."""
    default_rate: ClassVar[float] = 20.0
    """``command_rate`` (Hz) when the configuration gives none."""
    min_rate: ClassVar[float] = 0.0
    """The lowest ``command_rate`` the base tolerates (its own command timeout needs more)."""
    supervise_period: ClassVar[float] = 0.0
    """Seconds between :meth:`supervise` calls (0: the profile needs none)."""

    def __init__(self, options: Any, link: Link, *, odom_timeout: float) -> None:
        self.opts = options
        self.link = link
        self.odom_timeout = odom_timeout

    def start(self) -> None:  # noqa: B027 - optional hook
        """Bring the base up (called once, on the constructing thread, before any command);
        raise :class:`~bridges.BridgeError` when it cannot be."""

    @abstractmethod
    def command(self, linear: float, angular: float) -> list[can.Message]:
        """The frames of one velocity command (m/s, rad/s, already within the limits)."""

    @abstractmethod
    def on_frame(self, msg: can.Message) -> None:
        """Handle one received data frame (receive thread); ignore frames of other devices,
        raise :class:`MalformedFrame` for one of this base's frames that cannot be used."""

    def supervise(self, now: float) -> None:  # noqa: B027 - optional hook
        """Periodic checks (``now``: ``time.monotonic()``), on the bridge's supervisor thread."""

    def stale(self, now: float) -> str | None:
        """Feedback the base must keep sending that is missing (``None``: all is well)."""
        return None

    def stop(self) -> None:  # noqa: B027 - optional hook
        """Leave the base idle (called once, after the last zero command, before the bus
        closes, while frames are still received; also when :meth:`start` raised, after
        whatever part of it was done); must not raise."""

    @property
    @abstractmethod
    def source(self) -> str:
        """The frames odometry comes from, for messages (``"Pose + Motion frames"``)."""


def option_names(cls: type[Any]) -> list[str]:
    """The keys of an options dataclass."""
    return [f.name for f in dataclasses.fields(cls)]
