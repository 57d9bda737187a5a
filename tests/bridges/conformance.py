"""The contract every bridge is held to: the same motions, the same expectations.

A bridge's test module subclasses :class:`BridgeConformance` and provides a ``bridge`` fixture
that builds a fresh, open bridge (and closes it afterwards)::

    from conformance import BridgeConformance

    class TestMyBridge(BridgeConformance):
        @pytest.fixture
        def bridge(self):
            with MyBridge(...) as b:
                yield b

Motions that need to teleport the robot (or to drive it into a wall) run only on bridges that
can reset and describe their arena; they are skipped, not failed, on a real robot. Tolerances are
class attributes a bridge may loosen with a reason (real odometry is noisier than a simulator).
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Iterator

import pytest

from bridges import (
    BridgeClosedError,
    BridgeError,
    Pose2D,
    ResetNotSupportedError,
    RobotBridge,
    RobotState,
    wrap_angle,
)

SPEED = 0.4
"""Forward test speed, m/s (within every sensible base's limits)."""
TURN = 1.2
"""Test yaw rate, rad/s."""


class BridgeConformance:
    """Reusable conformance tests; subclass it and define a ``bridge`` fixture."""

    distance_tolerance = 0.15
    """Relative error allowed on distance travelled and angle turned over a steady motion."""
    drift_tolerance = 0.03
    """Metres the centre may move while turning in place / while holding still."""
    spin_up_steps = 3
    """Control periods allowed for the base to reach a commanded speed."""

    @pytest.fixture
    def bridge(self) -> Iterator[RobotBridge]:  # pragma: no cover - every subclass overrides it
        raise NotImplementedError("a conformance test module must define a `bridge` fixture")

    # -- helpers ---------------------------------------------------------------------------------

    @staticmethod
    def _start(bridge: RobotBridge) -> RobotState:
        """A state at rest in free space (the home pose where the bridge can reset)."""
        return bridge.reset() if bridge.can_reset else bridge.step(0.0, 0.0)

    @staticmethod
    def _hold(bridge: RobotBridge, linear: float, angular: float, steps: int) -> RobotState:
        state = bridge.state()
        for _ in range(steps):
            state = bridge.step(linear, angular)
        return state

    @staticmethod
    def _open_pose(bridge: RobotBridge, run: float) -> Pose2D:
        """A pose with ``run`` metres of free space straight ahead (needs an arena)."""
        arena = bridge.arena
        assert arena is not None
        r = bridge.robot_radius + 0.1
        step = 0.1
        n = int(arena.half / step)
        for i in range(-n, n + 1):
            for j in range(-n, n + 1):
                x, y = i * step, j * step
                if all(arena.is_free(x + k * 0.05, y, r) for k in range(int(run / 0.05) + 1)):
                    return Pose2D(x, y, 0.0)
        pytest.skip(f"arena {arena.name!r} has no {run} m straight run")

    @staticmethod
    def _row_facing_wall(bridge: RobotBridge, x: float) -> float:
        """A ``y`` from which the way from ``x`` to the +x wall is free of obstacles."""
        arena = bridge.arena
        assert arena is not None
        r = bridge.robot_radius + 0.05
        xs = [x + k * 0.05 for k in range(int((arena.half - r - x) / 0.05) + 1)]
        for j in range(int(arena.half * 10)):
            for y in (j / 10, -j / 10):
                if all(arena.is_free(px, y, r) for px in xs):
                    return y
        pytest.skip(f"arena {arena.name!r} has no free row towards its +x wall")

    @staticmethod
    def _needs_world(bridge: RobotBridge) -> None:
        if not bridge.can_reset or bridge.arena is None:
            pytest.skip("needs a bridge that can reset and describes its arena")

    # -- the state ------------------------------------------------------------------------------

    def test_state_is_well_formed(self, bridge: RobotBridge) -> None:
        state = self._start(bridge)
        for key in ("x", "y", "yaw", "linear", "angular", "stamp"):
            assert math.isfinite(getattr(state, key)), key
        assert -math.pi <= state.yaw < math.pi
        assert isinstance(state.collided, bool)
        assert state.stamp >= 0
        if bridge.range_angles:
            assert state.ranges is not None
            assert len(state.ranges) == len(bridge.range_angles)
            assert all(0 <= r <= bridge.range_max + 1e-9 for r in state.ranges)
        else:
            assert state.ranges is None
        assert bridge.state() == state

    def test_stamp_advances_one_period_per_step(self, bridge: RobotBridge) -> None:
        start = self._start(bridge)
        stamps = [start.stamp] + [bridge.step(0.0, 0.0).stamp for _ in range(5)]
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        # steps last a period, and none is cut short; a loaded machine wakes a step late now
        # and then (one long gap is not the bridge's fault), and a stamp is the newest
        # sample's, so a gap can be short by one sample interval of the base
        assert all(gap >= 0.5 * bridge.period for gap in gaps), gaps
        assert statistics.median(gaps) == pytest.approx(bridge.period, rel=0.2), gaps

    # -- the motions ----------------------------------------------------------------------------

    def test_forward_moves_along_heading(self, bridge: RobotBridge) -> None:
        if bridge.can_reset and bridge.arena is not None:
            start = bridge.reset(self._open_pose(bridge, 1.2))
        else:
            start = self._start(bridge)
        spun = self._hold(bridge, SPEED, 0.0, self.spin_up_steps)
        steps = 6
        end = self._hold(bridge, SPEED, 0.0, steps)
        travelled = math.hypot(end.x - spun.x, end.y - spun.y)
        # over the time the base measured (on a wall clock a loaded machine stretches a period;
        # that the periods hold is test_stamp_advances_one_period_per_step's job)
        assert travelled == pytest.approx(
            SPEED * (end.stamp - spun.stamp), rel=self.distance_tolerance
        ), (spun, end)
        heading = math.atan2(end.y - start.y, end.x - start.x)
        assert abs(wrap_angle(heading - start.yaw)) < 0.1
        assert abs(wrap_angle(end.yaw - start.yaw)) < 0.1
        assert end.linear == pytest.approx(SPEED, rel=self.distance_tolerance)
        assert not end.collided

    @pytest.mark.parametrize("direction", [1.0, -1.0], ids=["left", "right"])
    def test_rotation_turns_in_place(self, bridge: RobotBridge, direction: float) -> None:
        start = self._start(bridge)
        spun = self._hold(bridge, 0.0, direction * TURN, self.spin_up_steps)
        steps = 4
        end = self._hold(bridge, 0.0, direction * TURN, steps)
        turned = wrap_angle(end.yaw - spun.yaw)
        assert turned == pytest.approx(
            direction * TURN * (end.stamp - spun.stamp), rel=self.distance_tolerance
        ), (spun, end)
        assert math.hypot(end.x - start.x, end.y - start.y) < self.drift_tolerance
        assert end.angular == pytest.approx(direction * TURN, rel=self.distance_tolerance)

    def test_zero_command_holds_still(self, bridge: RobotBridge) -> None:
        start = self._start(bridge)
        end = self._hold(bridge, 0.0, 0.0, 5)
        assert math.hypot(end.x - start.x, end.y - start.y) < self.drift_tolerance
        assert abs(wrap_angle(end.yaw - start.yaw)) < 0.02
        assert abs(end.linear) < 0.02
        assert not end.collided

    def test_commands_are_clipped_to_the_limits(self, bridge: RobotBridge) -> None:
        self._start(bridge)
        bridge.step(10 * bridge.max_linear, -10 * bridge.max_angular)
        assert bridge.last_command == (bridge.max_linear, -bridge.max_angular)
        bridge.step(-10 * bridge.max_linear, 0.0)
        assert bridge.last_command == (-bridge.max_linear, 0.0)

    def test_turn_rate_never_exceeds_the_limit(self, bridge: RobotBridge) -> None:
        self._start(bridge)
        state = self._hold(bridge, 0.0, 100.0, self.spin_up_steps + 2)
        assert abs(state.angular) <= bridge.max_angular * (1 + self.distance_tolerance)

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_commands_are_refused(self, bridge: RobotBridge, bad: float) -> None:
        before = self._start(bridge)
        with pytest.raises(ValueError, match="finite"):
            bridge.step(bad, 0.0)
        with pytest.raises(ValueError, match="finite"):
            bridge.step(0.0, bad)
        assert bridge.state() == before
        bridge.step(0.0, 0.0)  # still usable

    # -- reset ----------------------------------------------------------------------------------

    def test_reset_places_the_robot_at_rest(self, bridge: RobotBridge) -> None:
        if not bridge.can_reset:
            with pytest.raises(ResetNotSupportedError):
                bridge.reset(Pose2D(0.0, 0.0, 0.0))
            return
        self._hold(bridge, SPEED, TURN, 3)
        pose = self._open_pose(bridge, 0.5) if bridge.arena is not None else Pose2D(0.0, 0.0)
        pose = Pose2D(pose.x, pose.y, 1.0)
        state = bridge.reset(pose)
        assert (state.x, state.y) == pytest.approx((pose.x, pose.y), abs=1e-3)
        assert state.yaw == pytest.approx(1.0, abs=1e-3)
        assert (state.linear, state.angular) == pytest.approx((0.0, 0.0), abs=1e-6)
        assert not state.collided

    def test_reset_then_same_commands_is_deterministic(self, bridge: RobotBridge) -> None:
        if not bridge.can_reset:
            pytest.skip("cannot reset")
        motions = [(SPEED, 0.0)] * 4 + [(0.0, TURN)] * 3 + [(SPEED, -TURN / 2)] * 4

        def run() -> list[tuple[float, ...]]:
            bridge.reset()
            return [
                (s.x, s.y, s.yaw, s.linear, s.angular, float(s.collided))
                for s in (bridge.step(v, w) for v, w in motions)
            ]

        first = run()
        self._hold(bridge, -SPEED, TURN, 7)  # some unrelated history in between
        assert run() == first

    # -- the world ------------------------------------------------------------------------------

    def test_driving_into_a_wall_reports_a_collision(self, bridge: RobotBridge) -> None:
        self._needs_world(bridge)
        arena = bridge.arena
        assert arena is not None
        # Face the +x wall from 0.3 m away from touching it, on a free row.
        x = arena.half - bridge.robot_radius - 0.3
        bridge.reset(Pose2D(x, self._row_facing_wall(bridge, x), 0.0))
        states = [bridge.step(SPEED, 0.0) for _ in range(15)]
        assert any(s.collided for s in states)
        first = next(i for i, s in enumerate(states) if s.collided)
        assert first >= 1, "collided before reaching the wall"
        assert max(s.x for s in states) < arena.half, "went through the wall"

    def test_free_space_motion_reports_no_collision(self, bridge: RobotBridge) -> None:
        self._needs_world(bridge)
        bridge.reset(self._open_pose(bridge, 1.0))
        assert not any(bridge.step(SPEED, 0.0).collided for _ in range(8))

    def test_ranges_measure_the_distance_to_a_wall(self, bridge: RobotBridge) -> None:
        if not bridge.range_angles:
            pytest.skip("bridge has no range readings")
        self._needs_world(bridge)
        arena = bridge.arena
        assert arena is not None
        ahead = min(range(len(bridge.range_angles)), key=lambda i: abs(bridge.range_angles[i]))
        gap = min(bridge.range_max * 0.6, arena.half)
        x = arena.half - gap
        state = bridge.reset(Pose2D(x, self._row_facing_wall(bridge, x), 0.0))
        assert state.ranges is not None
        assert state.ranges[ahead] == pytest.approx(gap, abs=0.02)

    # -- stopping ------------------------------------------------------------------------------

    def test_halt_zeroes_the_command_and_recover_starts_at_rest(self, bridge: RobotBridge) -> None:
        self._start(bridge)
        bridge.step(SPEED, TURN)
        bridge.halt()
        assert bridge.last_command == (0.0, 0.0)
        state = bridge.recover()
        assert bridge.last_command == (0.0, 0.0)
        assert not state.collided
        assert bridge.status.state == "ok"
        stopped = self._hold(bridge, 0.0, 0.0, self.spin_up_steps)
        assert stopped.linear == pytest.approx(0.0, abs=0.02)

    def test_halt_is_safe_at_any_time(self, bridge: RobotBridge) -> None:
        bridge.halt()  # before anything was driven
        self._start(bridge)
        bridge.close()
        bridge.halt()  # and after close
        assert bridge.status.state == "closed"
        with pytest.raises(BridgeClosedError):
            bridge.recover()

    # -- lifecycle ------------------------------------------------------------------------------

    def test_close_is_idempotent_and_final(self, bridge: RobotBridge) -> None:
        self._start(bridge)
        bridge.close()
        bridge.close()
        assert bridge.closed
        with pytest.raises(BridgeClosedError):
            bridge.step(0.0, 0.0)
        with pytest.raises(BridgeError):
            bridge.state()

    def test_context_manager_closes(self, bridge: RobotBridge) -> None:
        with bridge as entered:
            assert entered is bridge
            self._start(bridge)
        assert bridge.closed
