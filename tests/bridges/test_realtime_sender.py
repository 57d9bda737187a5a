"""The command stream of ``bridges/realtime.py`` when putting a command on the wire blocks.

A send can block for seconds (rclpy's ``publish`` over Fast DDS's shared memory, with another
subscriber of ``cmd_vel`` frozen holding a lock of the transport: measured 1.0 s, then
1.7 s). It must hold up nothing but the sends after it: odometry is still taken, steps still
last their period, an emergency stop or lost odometry is still registered and reported on
time, and once the send returns the base gets the newest command (zero) next, not the stale
ones decided meanwhile. In-process, on a bridge whose ``_send`` blocks when told to."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from bridges import BridgeError, EmergencyStopError, FeedbackLostError, RobotState
from bridges.realtime import RealtimeBridge, RealtimeConfig

PERIOD = 0.1
ODOM_TIMEOUT = 0.3
BLOCK = 1.5
"""Seconds the blocked send lasts unless the test releases it first."""
SLACK = 0.25
"""What a loaded host may add to a bound."""
ZERO = (0.0, 0.0)


class _Stalling(RealtimeBridge):
    """Odometry at 50 Hz from a thread of its own (until :meth:`lose_odometry`); every send
    recorded as it starts; the send after :meth:`stall` blocks until :meth:`unstall` (or
    :data:`BLOCK` seconds)."""

    name = "stalling"

    def __init__(self) -> None:
        super().__init__(RealtimeConfig(period=PERIOD, odom_timeout=ODOM_TIMEOUT))
        self.sends: list[tuple[float, tuple[float, float]]] = []
        self.stalled = threading.Event()  # a send is blocked now
        self.shut_down_after: int | None = None  # sends made before _shutdown ran
        self.fail: Exception | None = None  # what every send raises, when set
        self._stall_next = False
        self._release = threading.Event()
        self._quiet = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)
        self._feeder.start()
        self._start_stream()

    def _feed(self) -> None:
        while not self._quiet.wait(0.02):
            self._odometry_arrived(time.monotonic())

    def lose_odometry(self) -> None:
        self._quiet.set()
        self._feeder.join(timeout=2.0)  # (no sample comes after this returns)

    def stall(self) -> None:
        """Make the next send block; return once it does."""
        self._stall_next = True
        assert self.stalled.wait(2.0), "no send within 2 s"  # (the stream re-sends at 20 Hz)

    def unstall(self) -> tuple[float, bool]:
        """Let the blocked send return: when that was, and whether it was still blocked then
        (it returns by itself after :data:`BLOCK` seconds)."""
        blocked = self.stalled.is_set()
        released = time.monotonic()
        self._release.set()
        return released, blocked

    def sent_after(self, t: float, n: int = 1) -> list[tuple[float, float]]:
        """The first ``n`` commands whose send started after ``t``, waiting up to 2 s for them."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            later = [c for s, c in list(self.sends) if s > t]
            if len(later) >= n:
                return later[:n]
            time.sleep(0.01)
        raise AssertionError(f"fewer than {n} sends after the stall")

    def _send(self, linear: float, angular: float) -> None:
        self.sends.append((time.monotonic(), (linear, angular)))
        if self.fail is not None:
            raise self.fail
        if self._stall_next:
            self._stall_next = False
            self.stalled.set()
            self._release.wait(BLOCK)
            self.stalled.clear()

    def _to_state(self, sample: Any, collided: bool) -> RobotState:
        return RobotState(
            x=0.0, y=0.0, yaw=0.0, linear=0.0, angular=0.0, collided=collided, stamp=sample
        )

    def _source(self) -> tuple[str, str]:
        return "from the test's feeder", "a test"

    def _shutdown(self) -> None:
        self.shut_down_after = len(self.sends)
        self._quiet.set()
        self._release.set()


@pytest.fixture
def bridge() -> Iterator[_Stalling]:
    b = _Stalling()
    try:
        yield b
    finally:
        b.close()


def _timed_step(bridge: _Stalling, linear: float) -> tuple[float, RobotState]:
    began = time.monotonic()
    state = bridge.step(linear, 0.0)
    return time.monotonic() - began, state


def test_a_blocked_send_holds_up_no_step_and_no_emergency_stop(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    # Execute: a send blocks; meanwhile the robot steps on, then the emergency stop engages
    bridge.stall()
    stalled_at = time.monotonic()
    first, _ = _timed_step(bridge, 0.5)
    second, state = _timed_step(bridge, 0.4)
    began = time.monotonic()
    bridge._note_estop(True)  # (the receive thread's call)
    estop_took = time.monotonic() - began
    status = bridge.status.state
    with pytest.raises(EmergencyStopError):
        bridge.step(0.4, 0.0)
    released, blocked = bridge.unstall()
    after = bridge.sent_after(released, 3)
    # Assert: steps lasted their period and returned odometry taken during the stall; the
    # e-stop was registered at once; once the send returned the base got zero, only zero
    assert first <= PERIOD + SLACK and second <= PERIOD + SLACK, (first, second)
    assert state.stamp > stalled_at
    assert estop_took < SLACK and status == "estop"
    assert blocked  # (all of it while the send was still blocked)
    assert after == [ZERO] * 3


def test_odometry_lost_while_a_send_blocks_ends_the_step_on_time(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    # Execute: a send blocks, then odometry stops in the middle of a step
    bridge.stall()
    began = time.monotonic()
    bridge.lose_odometry()
    with pytest.raises(FeedbackLostError):
        bridge.step(0.5, 0.0)
    took = time.monotonic() - began
    status = bridge.status.state
    released, blocked = bridge.unstall()
    after = bridge.sent_after(released, 2)
    # Assert: the step ended when odometry was odom_timeout old (not when the send returned;
    # its halt waited a period for its zero), the status said why, and the base's next
    # command was zero, never the step's 0.5
    assert took <= 2 * PERIOD + ODOM_TIMEOUT + SLACK, took
    assert status == "feedback_lost" and blocked
    assert after == [ZERO] * 2
    assert all(c != (0.5, 0.0) for _, c in bridge.sends)


def test_close_sends_its_zero_before_it_releases_the_transport(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    # Execute: close while a send blocks (for less than close waits)
    bridge.stall()
    began = time.monotonic()
    bridge.close()
    took = time.monotonic() - began
    # Assert: close waited for the blocked send, then for its zero, then released the transport
    assert bridge.sends[-1][1] == ZERO
    assert bridge.shut_down_after == len(bridge.sends)
    assert took < BLOCK + SLACK
    assert bridge.commands_sent == len(bridge.sends)


def test_a_send_that_fails_is_a_fault_and_fails_the_step(bridge: _Stalling) -> None:
    bridge.state()
    # Execute: the transport starts failing
    bridge.fail = OSError("the bus is down")
    began = time.monotonic()
    with pytest.raises(BridgeError, match="the bus is down"):
        bridge.step(0.3, 0.0)
    took = time.monotonic() - began
    status = bridge.status
    # Assert: the step failed at once with the send's error, and the fault is latched
    assert took <= PERIOD + SLACK
    assert status.state == "fault" and status.detail == "cannot send commands: the bus is down"
