"""The robot interface every bridge implements, its state type and its exceptions.

A bridge moves a mobile base and reports what it did; it knows nothing of rewards or goals.
The public methods of :class:`RobotBridge` own every check (closed bridge, finite commands,
velocity limits, deadlines, whether the platform can reset) and call small backend hooks
(``_step``, ``_reset``, ``_close``) that only talk to the platform, the way python-can's
``BusABC.recv`` owns timeouts around ``_recv_internal``. So a new bridge is a few hooks, and
every bridge enforces the same contract.
"""

from __future__ import annotations

import contextlib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Self

import numpy as np
import numpy.typing as npt

from bridges.geometry import Arena, Pose2D


class BridgeError(Exception):
    """Base class of every error a bridge raises."""


class BridgeUnavailableError(BridgeError):
    """The bridge cannot be used here: unknown name, or its optional dependencies are missing."""


class ResetNotSupportedError(BridgeError):
    """The platform cannot be reset to a pose (a real robot cannot teleport)."""


class BridgeTimeoutError(BridgeError):
    """The platform did not answer within the bridge's deadline."""


class BridgeClosedError(BridgeError):
    """The bridge was used after :meth:`RobotBridge.close`."""


class EpisodeInterrupted(BridgeError):
    """The base was stopped and the running episode cannot go on (the task truncates it).

    Raised by :meth:`RobotBridge.step` after the bridge has already commanded zero: an emergency
    stop, lost feedback, a geofence left. ``reason`` is a short machine-readable word for logs
    and ``info``; ``state`` is the last state measured (``None`` if there is none)."""

    reason: ClassVar[str] = "interrupted"

    def __init__(self, message: str, state: RobotState | None = None) -> None:
        super().__init__(message)
        self.state = state


class FeedbackLostError(EpisodeInterrupted, BridgeTimeoutError):
    """No fresh odometry within the bridge's ``odom_timeout``: the base was stopped."""

    reason = "feedback_lost"


class EmergencyStopError(EpisodeInterrupted):
    """The emergency stop is engaged: the base was stopped and gets zero until it clears."""

    reason = "estop"


class GeofenceError(EpisodeInterrupted):
    """The base left its geofence (``max_distance`` from where it started) and was stopped."""

    reason = "geofence"


class FeedbackInvalidError(EpisodeInterrupted):
    """The platform reported a state that is not a state (a NaN or infinite pose, velocity,
    stamp or range): the base was stopped. A policy fed it would act on garbage: a NaN
    observation makes a Q-network's argmax pick its first action, "forward", every step."""

    reason = "feedback_invalid"


class RecoveryError(BridgeError):
    """The base could not be made ready for an episode (stuck against an obstacle, outside its
    geofence, e-stop held) and nobody cleared it in time: it stands still, waiting for an
    operator."""


@dataclass(frozen=True, kw_only=True, slots=True)
class RobotState:
    """What a bridge reports after each control period.

    Pose on the ground plane (``x``, ``y``: the paper's ``x``, ``z``), body-frame velocities,
    whether the base touched anything but the floor during the last control period, optional
    range readings and the time the state was measured.
    """

    x: float
    """Position along the arena's x axis, metres."""
    y: float
    """Position along the arena's second ground axis (Unity's z), metres."""
    yaw: float
    """Heading, radians in ``[-pi, pi)``, counter-clockwise from +x."""
    linear: float
    """Forward speed in the body frame, m/s."""
    angular: float
    """Yaw rate, rad/s (positive turns left)."""
    collided: bool
    """Contact with a wall or obstacle (not the floor, not a goal marker) in the last period."""
    ranges: tuple[float, ...] | None = None
    """Range-sensor distances from the base centre, metres, one per :attr:`RobotBridge.range_angles`
    (``range_max`` where nothing was hit); ``None`` on a bridge without range sensing."""
    stamp: float
    """When the state was measured, seconds (simulated time on a simulator)."""

    @property
    def pose(self) -> Pose2D:
        """The planar pose as a :class:`Pose2D`."""
        return Pose2D(self.x, self.y, self.yaw)


@dataclass(frozen=True, kw_only=True, slots=True)
class BridgeStatus:
    """What a bridge is doing, for an operator."""

    state: str
    """``ok`` (driven or standing by), ``estop``, ``feedback_lost``, ``recovering``,
    ``operator_needed``, ``fault`` or ``closed``."""
    detail: str = ""
    """A sentence saying why, when the state is not ``ok``."""


class RobotBridge(ABC):
    """A mobile base driven by velocity commands, one control period at a time.

    Subclasses call ``super().__init__(...)`` with their control period and velocity limits and
    implement the hooks ``_step``, ``_close`` and, where the platform can, ``_reset``.
    """

    name: ClassVar[str] = "robot"
    """Registry name of the bridge, used in messages."""
    can_reset: ClassVar[bool] = False
    """Whether :meth:`reset` can put the robot at a pose (a simulator can, a real robot cannot)."""

    def __init__(
        self,
        *,
        period: float,
        max_linear: float,
        max_angular: float,
        step_timeout: float | None = None,
    ) -> None:
        for key, value in (
            ("period", period),
            ("max_linear", max_linear),
            ("max_angular", max_angular),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a finite number > 0, got {value!r}")
        if step_timeout is not None and not (math.isfinite(step_timeout) and step_timeout > 0):
            raise ValueError(f"step_timeout must be a finite number > 0, got {step_timeout!r}")
        self._period = float(period)
        self._max_linear = float(max_linear)
        self._max_angular = float(max_angular)
        self._step_timeout = step_timeout
        self._closed = False
        self._state: RobotState | None = None
        self._command = (0.0, 0.0)
        self._annotations: dict[str, str] = {}

    # -- what the platform is ------------------------------------------------------------------

    @property
    def period(self) -> float:
        """Control period: how long one :meth:`step` lasts, seconds."""
        return self._period

    @property
    def max_linear(self) -> float:
        """Largest forward or backward speed a command may ask for, m/s."""
        return self._max_linear

    @property
    def max_angular(self) -> float:
        """Largest yaw rate a command may ask for, rad/s."""
        return self._max_angular

    @property
    def step_timeout(self) -> float | None:
        """Deadline for the platform's answer to one :meth:`step`, seconds (``None``: none)."""
        return self._step_timeout

    @property
    def arena(self) -> Arena | None:
        """The world's walls and obstacles where the bridge knows them, else ``None``."""
        return None

    @property
    def robot_radius(self) -> float:
        """Radius of a disc covering the base's footprint, metres."""
        return 0.25

    @property
    def range_angles(self) -> tuple[float, ...]:
        """Directions of the range readings, radians in the body frame (empty: no ranges)."""
        return ()

    @property
    def range_max(self) -> float:
        """Largest distance a range reading reports, metres."""
        return math.inf

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def last_command(self) -> tuple[float, float]:
        """The ``(linear, angular)`` command last sent, after clipping to the limits."""
        return self._command

    # -- what the platform does ----------------------------------------------------------------

    def step(self, linear: float, angular: float) -> RobotState:
        """Send a velocity command, advance one control period and return the new state.

        ``linear`` (m/s) and ``angular`` (rad/s) are clipped to ``+-max_linear`` and
        ``+-max_angular``; a non-finite value is a ``ValueError`` and sends nothing. Raises
        :class:`BridgeTimeoutError` when the platform does not answer within ``step_timeout``.
        """
        self._check_open()
        for key, value in (("linear", linear), ("angular", angular)):
            if not math.isfinite(value):
                raise ValueError(f"{key} velocity must be finite, got {value!r}")
        linear = min(max(float(linear), -self._max_linear), self._max_linear)
        angular = min(max(float(angular), -self._max_angular), self._max_angular)
        self._command = (linear, angular)
        try:
            state = self._step(linear, angular, self._step_timeout)
            if state is None:
                raise BridgeTimeoutError(
                    f"bridge {self.name!r}: no state within step_timeout={self._step_timeout} s"
                )
            self._check_state(state)
        except BaseException as exc:  # whatever went wrong, the base is stopped first
            with contextlib.suppress(Exception):
                self.halt()
            if isinstance(exc, EpisodeInterrupted) and exc.state is not None:
                self._state = exc.state
            raise
        self._state = state
        return state

    def halt(self) -> None:
        """Command zero now and keep the base still until the next :meth:`step`.

        The navigation task calls it whenever an episode ends; real-time bridges also do it by
        themselves when no step follows within a control period. Safe to call at any time, on
        a closed bridge too (it then does nothing)."""
        if self._closed:
            return
        self._command = (0.0, 0.0)
        self._halt()

    def recover(self) -> RobotState:
        """Make the robot ready to start an episode where it stands, and return that state.

        This is the task's reset on a bridge that cannot teleport: the base is stopped, and a
        real-time bridge first backs away from an obstacle it touches, returns inside its
        geofence and waits for an emergency stop to clear. Raises :class:`RecoveryError` when
        the base cannot be made ready and nobody clears it in time (it is left standing)."""
        self._check_open()
        self.halt()
        state = self._recover()
        try:
            self._check_state(state)
        except FeedbackInvalidError:
            self.halt()
            raise
        self._state = state
        return state

    @property
    def status(self) -> BridgeStatus:
        """What the bridge is doing now, for operators (logs, a status topic)."""
        return BridgeStatus(state="closed" if self._closed else "ok")

    def annotate(self, **values: object) -> None:
        """Attach facts about the robot for operators (``round=3``, ``model_version=7``,
        ``episode=120``, ...). A bridge with a status output (the ``ros2`` bridge's
        diagnostics) shows the latest of each; the others just keep them."""
        self._annotations.update({key: str(value) for key, value in values.items()})

    @property
    def annotations(self) -> dict[str, str]:
        """The latest value of everything :meth:`annotate` was given."""
        return dict(self._annotations)

    def state(self) -> RobotState:
        """The latest state (from the last :meth:`step` or :meth:`reset`), without moving."""
        self._check_open()
        if self._state is None:
            state = self._read_state()
            self._check_state(state)
            self._state = state
        return self._state

    def reset(self, pose: Pose2D | None = None) -> RobotState:
        """Put the robot, at rest, at ``pose`` (``None``: the platform's home pose).

        Raises :class:`ResetNotSupportedError` on a platform that cannot (a real robot).
        """
        self._check_open()
        if not self.can_reset:
            raise ResetNotSupportedError(
                f"bridge {self.name!r} cannot reset the robot to a pose (a real robot cannot "
                "teleport): move it there yourself, or reset only the task"
            )
        self._command = (0.0, 0.0)
        state = self._reset(pose)
        self._check_state(state)
        self._state = state
        return state

    def show_marker(self, x: float, y: float) -> None:
        """Show a goal marker at ``(x, y)`` where the platform can draw one (else nothing).

        A marker is never an obstacle: it does not collide and does not appear in ranges.
        """
        self._check_open()
        self._show_marker(float(x), float(y))

    def render_rgb(self, width: int = 320, height: int = 320) -> npt.NDArray[np.uint8] | None:
        """A top-down ``(height, width, 3)`` picture of the world, or ``None`` if unsupported."""
        self._check_open()
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        return self._render_rgb(width, height)

    def close(self) -> None:
        """Stop the robot and release the platform; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _check_state(self, state: RobotState) -> None:
        """Raise :class:`FeedbackInvalidError` for a state with a NaN or infinite number
        (ranges may be infinite: "no return"; not NaN)."""
        bad = [
            name
            for name in ("x", "y", "yaw", "linear", "angular", "stamp")
            if not math.isfinite(getattr(state, name))
        ]
        if state.ranges is not None and any(math.isnan(r) for r in state.ranges):
            bad.append("ranges")
        if bad:
            raise FeedbackInvalidError(
                f"bridge {self.name!r} reported a non-finite {', '.join(bad)}: the base was "
                "stopped (a driver or sensor fault)"
            )

    def _check_open(self) -> None:
        if self._closed:
            raise BridgeClosedError(f"bridge {self.name!r} is closed")

    # -- backend hooks ---------------------------------------------------------------------------

    @abstractmethod
    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        """Apply the (already checked) command for one period; ``None`` if ``timeout`` passed."""

    @abstractmethod
    def _read_state(self) -> RobotState:
        """Measure the current state without commanding anything."""

    def _reset(self, pose: Pose2D | None) -> RobotState:
        """Teleport the robot (only called when ``can_reset`` is true)."""
        raise ResetNotSupportedError(f"bridge {self.name!r} does not implement reset")

    def _halt(self) -> None:  # noqa: B027 - optional hook
        """Put a zero command on the wire now; the default (a simulator: nothing moves
        between steps) has nothing to do."""

    def _recover(self) -> RobotState:
        """Bring the base to a state an episode may start from; the default measures it."""
        return self._read_state()

    def _show_marker(self, x: float, y: float) -> None:  # noqa: B027 - optional hook
        """Draw a goal marker; the default draws nothing."""

    def _render_rgb(self, width: int, height: int) -> npt.NDArray[np.uint8] | None:
        """Render a top-down picture; the default cannot."""
        return None

    @abstractmethod
    def _close(self) -> None:
        """Stop the base and release the platform (called once)."""
