"""A tiny pure-Python bridge for tests: an ideal unicycle that, like a real robot, cannot reset.

It integrates the commanded twist exactly (``bridges.kinematics.advance`` in a world without
walls), has no world model and no range sensor. Tests use it to hold the conformance suite
itself to account (it must pass on a non-simulator bridge), to exercise the base class's
checks, and as the target of a ``fedrl.bridges`` entry point.
"""

from __future__ import annotations

from bridges import Arena, RobotBridge, RobotState
from bridges.kinematics import BaseState, advance

_UNBOUNDED = Arena(name="unbounded", size=1e12)
"""A world whose walls are too far away to matter."""


class KinematicBridge(RobotBridge):
    """An ideal unicycle starting at the origin; ``answer=False`` simulates a silent robot."""

    name = "kinematic"

    def __init__(
        self,
        *,
        period: float = 0.2,
        max_linear: float = 1.0,
        max_angular: float = 3.0,
        step_timeout: float | None = 0.5,
        answer: bool = True,
    ) -> None:
        super().__init__(
            period=period, max_linear=max_linear, max_angular=max_angular, step_timeout=step_timeout
        )
        self.answer = answer
        self.closed_calls = 0
        self._pose = (0.0, 0.0, 0.0)
        self._twist = (0.0, 0.0)
        self._time = 0.0

    def _step(self, linear: float, angular: float, timeout: float | None) -> RobotState | None:
        if not self.answer:
            return None
        x, y, yaw = self._pose
        moved = advance(BaseState(x, y, yaw), linear, angular, self.period, _UNBOUNDED, 0.0)
        self._pose = (moved.x, moved.y, moved.yaw)
        self._twist = (linear, angular)
        self._time += self.period
        return self._read_state()

    def _read_state(self) -> RobotState:
        x, y, yaw = self._pose
        return RobotState(
            x=x,
            y=y,
            yaw=yaw,
            linear=self._twist[0],
            angular=self._twist[1],
            collided=False,
            stamp=self._time,
        )

    def _close(self) -> None:
        self.closed_calls += 1


class NotABridge:
    """Registered by a broken plugin in the registry tests."""
