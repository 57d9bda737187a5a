"""The command stream of ``bridges/realtime.py`` when putting a command on the wire blocks, or
a status listener does.

A send can block for seconds (rclpy's ``publish`` over Fast DDS's shared memory, with another
subscriber of ``cmd_vel`` frozen holding a lock of the transport: measured 1.0 s, then
1.7 s). It must hold up nothing but the sends after it: odometry is still taken, steps still
last their period, an emergency stop or lost odometry is still registered and reported on
time, and once the send returns the base gets the newest command (zero) next, not the stale
ones decided meanwhile. A status listener that blocks (the ros2 bridge's publishes each change
on its status topic) must hold up none of that either: listeners are called from the bridge's
status thread, in order, and ``close`` gives them the last changes, waiting a bounded time. In
process, on a bridge whose ``_send`` blocks when told to."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from bridges import BridgeError, BridgeStatus, EmergencyStopError, FeedbackLostError, RobotState
from bridges.realtime import _STATUS_BACKLOG, _STATUS_WAIT, RealtimeBridge, RealtimeConfig

PERIOD = 0.1
ODOM_TIMEOUT = 0.3
BLOCK = 1.5
"""Seconds the blocked send (or status listener) lasts unless the test releases it first."""
STUCK = 3 * _STATUS_WAIT
"""Seconds a stuck status listener blocks unless the test releases it first (longer than close
waits for it)."""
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
        self.shut_down_at = 0.0  # when it ran (monotonic)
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
        self.shut_down_at = time.monotonic()
        self._quiet.set()
        self._release.set()


class _Listener:
    """A status listener that records each call (the status, the thread it runs on, when it
    returned) and blocks in the first until :meth:`release`, or ``block`` seconds (later calls
    wait out what is left of them)."""

    def __init__(self, block: float = BLOCK) -> None:
        self.block = block
        self.got: list[BridgeStatus] = []
        self.threads: set[str] = set()
        self.returned: list[float] = []
        self.entered = threading.Event()
        self._release = threading.Event()
        self._until: float | None = None

    def __call__(self, status: BridgeStatus) -> None:
        self.got.append(status)
        self.threads.add(threading.current_thread().name)
        if self._until is None:
            self._until = time.monotonic() + self.block
        self.entered.set()
        self._release.wait(max(0.0, self._until - time.monotonic()))
        self.returned.append(time.monotonic())

    def blocked(self) -> bool:
        """Whether the first call has begun and not returned."""
        return self.entered.is_set() and not self.returned

    def release(self) -> None:
        self._release.set()

    def states(self) -> list[str]:
        return [s.state for s in self.got]

    def wait_for(self, n: int) -> None:
        """Wait up to 2 s for ``n`` calls to have returned."""
        deadline = time.monotonic() + 2.0
        while len(self.returned) < n and time.monotonic() < deadline:
            time.sleep(0.01)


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


def _estop_and_try_a_step(bridge: _Stalling) -> tuple[float, str, float]:
    """Engage the emergency stop (the receive thread's call), then try a step: how long the
    call took, the status right after it, and how long until the step was refused."""
    began = time.monotonic()
    bridge._note_estop(True)
    engaged = time.monotonic() - began
    status = bridge.status.state
    with pytest.raises(EmergencyStopError):
        bridge.step(0.4, 0.0)
    return engaged, status, time.monotonic() - began


def test_a_blocked_send_holds_up_no_step_and_no_emergency_stop(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    # Execute: a send blocks; meanwhile the robot steps on, then the emergency stop engages
    bridge.stall()
    stalled_at = time.monotonic()
    first, _ = _timed_step(bridge, 0.5)
    second, state = _timed_step(bridge, 0.4)
    estop_took, status, _ = _estop_and_try_a_step(bridge)
    released, blocked = bridge.unstall()
    after = bridge.sent_after(released, 3)
    # Assert: steps lasted their period and returned odometry taken during the stall; the
    # e-stop was registered at once; once the send returned the base got zero, only zero
    assert first <= PERIOD + SLACK and second <= PERIOD + SLACK, (first, second)
    assert state.stamp > stalled_at
    assert estop_took < SLACK and status == "estop"
    assert blocked  # (all of it while the send was still blocked)
    assert after == [ZERO] * 3


def _lose_odometry_in_a_step(bridge: _Stalling) -> tuple[float, str]:
    """Stop odometry, then take a step (at 0.5 m/s) that must fail for it: how long until it
    failed, and the status right after it."""
    began = time.monotonic()
    bridge.lose_odometry()
    with pytest.raises(FeedbackLostError):
        bridge.step(0.5, 0.0)
    return time.monotonic() - began, bridge.status.state


def test_odometry_lost_while_a_send_blocks_ends_the_step_on_time(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    # Execute: a send blocks, then odometry stops in the middle of a step
    bridge.stall()
    took, status = _lose_odometry_in_a_step(bridge)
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


def test_a_blocked_status_listener_holds_up_no_emergency_stop_and_no_step(
    bridge: _Stalling,
) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    listener = _Listener()
    bridge.add_status_listener(listener)
    # Execute: the e-stop engages (the listener blocks on that change), a step is refused, the
    # e-stop is released and the robot steps on, all while the listener blocks
    began = time.monotonic()
    engaged_took, status, refused_took = _estop_and_try_a_step(bridge)
    bridge._note_estop(False)
    took, state = _timed_step(bridge, 0.3)
    blocked = listener.blocked()
    listener.release()
    bridge.close()
    # Assert: the e-stop was registered and refused the step at once, the step after its
    # release lasted its period and returned odometry taken meanwhile; the listener got both
    # changes, in order, once it returned
    assert engaged_took < SLACK and status == "estop"
    assert refused_took <= PERIOD + SLACK  # (the failed step's halt waits for its zero)
    assert took <= PERIOD + SLACK and state.stamp > began
    assert blocked
    assert listener.states() == ["estop", "ok"]


def test_a_blocked_status_listener_holds_up_no_lost_odometry_stop(bridge: _Stalling) -> None:
    bridge.state()
    bridge.step(0.3, 0.0)
    listener = _Listener()
    bridge.add_status_listener(listener)
    # Execute: odometry stops in the middle of a step (the listener blocks on feedback_lost)
    took, status = _lose_odometry_in_a_step(bridge)
    entered = listener.entered.wait(SLACK)
    after = bridge.sent_after(time.monotonic(), 2)
    blocked = listener.blocked()
    listener.release()
    bridge.close()
    # Assert: the step ended when odometry was odom_timeout old, the status said why at once,
    # and the stream went on sending zero while the listener blocked
    assert took <= 2 * PERIOD + ODOM_TIMEOUT + SLACK, took
    assert status == "feedback_lost" and entered and blocked
    assert after == [ZERO] * 2
    assert listener.states() == ["feedback_lost"]


def test_status_listeners_get_every_change_in_order_and_close_delivers_the_last(
    bridge: _Stalling,
) -> None:
    bridge.state()
    slow, other = _Listener(block=0.3), _Listener(block=0.0)
    bridge.add_status_listener(slow)
    bridge.add_status_listener(other)
    # Execute: changes while the first listener blocks on the first of them, then close
    for engaged in (True, False, True, False, True):
        bridge._note_estop(engaged)
    bridge._note_fault("the base reports a drive fault")
    began = time.monotonic()
    bridge.close()
    took = time.monotonic() - began
    # Assert: each listener got every change, in order, on the bridge's status thread, all
    # before close released the transport (the ros2 bridge's last, STALE status comes after)
    expected = ["estop", "ok", "estop", "ok", "estop", "fault"]
    assert slow.states() == other.states() == expected
    assert slow.got[-1].detail == "the base reports a drive fault"
    assert slow.threads == other.threads == {"stalling-status"}
    assert len(other.returned) == len(expected) and other.returned[-1] <= bridge.shut_down_at
    assert took <= _STATUS_WAIT + SLACK


def test_close_returns_in_bounded_time_with_a_stuck_status_listener(
    bridge: _Stalling, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")
    bridge.state()
    listener = _Listener(block=STUCK)
    bridge.add_status_listener(listener)
    try:
        # Execute: a change the listener gets stuck on, one that waits behind it, then close
        began = time.monotonic()
        bridge._note_estop(True)
        changes_took = time.monotonic() - began
        assert listener.entered.wait(2.0)  # (on the status thread, a moment later)
        began = time.monotonic()
        bridge._note_estop(False)
        changes_took += time.monotonic() - began
        began = time.monotonic()
        bridge.close()
        took = time.monotonic() - began
        stuck = listener.blocked()
    finally:
        listener.release()
    # Assert: the changes came at once; close gave up on the listener after _STATUS_WAIT, said
    # so, still released the transport; the listener got nothing after close returned, and
    # the status thread ended once it returned
    assert changes_took < SLACK
    assert _STATUS_WAIT <= took <= _STATUS_WAIT + SLACK and stuck
    assert bridge.shut_down_after is not None
    assert "a status listener still blocks" in caplog.text
    assert "1 status change(s) it has not got are dropped" in caplog.text
    thread = bridge._status_thread
    assert thread is not None
    thread.join(timeout=2.0)
    assert listener.states() == ["estop"] and not thread.is_alive()


def test_a_stuck_status_listener_gets_the_newest_changes_and_a_count_of_the_rest(
    bridge: _Stalling, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")
    bridge.state()
    listener = _Listener()
    bridge.add_status_listener(listener)
    # Execute: the listener blocks on the first change; 10 more than the backlog keeps follow
    began = time.monotonic()
    bridge._note_estop(True, "press 0")
    took = time.monotonic() - began
    assert listener.entered.wait(2.0)  # (on the status thread, a moment later)
    began = time.monotonic()
    presses = (_STATUS_BACKLOG + 10) // 2
    for i in range(1, presses + 1):
        bridge._note_estop(False)
        bridge._note_estop(True, f"press {i}")
    took += time.monotonic() - began
    blocked = listener.blocked()
    listener.release()
    listener.wait_for(1 + _STATUS_BACKLOG)
    # Assert: the changes came at once; the listener got the one it blocked on, then the
    # newest _STATUS_BACKLOG in order, and the log counts the 10 dropped
    assert took < SLACK and blocked
    changes = [BridgeStatus(state="estop", detail="press 0")]
    for i in range(1, presses + 1):
        changes += [BridgeStatus(state="ok"), BridgeStatus(state="estop", detail=f"press {i}")]
    assert listener.got == changes[:1] + changes[-_STATUS_BACKLOG:]
    assert "the 10 oldest status change(s) waiting for it were dropped" in caplog.text


def test_the_status_now_is_not_republished_ahead_of_changes_a_listener_has_not_got(
    bridge: _Stalling,
) -> None:
    # Prepare: a listener that blocks on the first change (as the ros2 bridge's publish can,
    # behind a frozen subscriber); its periodic republish goes through _with_settled_status
    bridge.state()
    listener = _Listener()
    bridge.add_status_listener(listener)
    republished: list[BridgeStatus] = []
    # Execute: three changes, the listener blocked on the first; a republish meanwhile, and
    # again once it has had them all
    bridge._note_estop(True)
    assert listener.entered.wait(2.0)
    bridge._note_estop(False)
    bridge._note_fault("the base reports a drive fault")
    while_behind = bridge._with_settled_status(republished.append)
    listener.release()
    listener.wait_for(3)
    settled = bridge._with_settled_status(republished.append)
    # Assert: nothing was republished while the listener was behind (the status then, "fault",
    # would have reached subscribers ahead of "ok" and "fault"); once it had every change, the
    # status now was
    assert not while_behind and settled
    assert listener.states() == ["estop", "ok", "fault"]
    assert [s.state for s in republished] == ["fault"]
