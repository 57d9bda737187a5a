"""Rules every real-time bridge shares (``bridges/realtime.py``), on the dbc and agilex
profiles' stand-in bases over a real python-can bus (the virtual interface, in one process):
what an operator reads once a fault is latched between episodes or an emergency stop is
released over another condition, and what a bridge that never hears its base says.
(Recovery's drive back into the geofence stops short of obstacles by the ranges, which only
the ros2 bridge has: test_ros2_safety.py.)"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can
from can_rig import rig_on, stuck_in_a_gap, until

from bridges import BridgeError, BridgeStatus, BridgeTimeoutError
from bridges.real_robot import CanBridge


def test_recovery_does_not_report_ok_over_a_latched_fault() -> None:
    crtl = can.Message(arbitration_id=0x04, is_error_frame=True, data=bytes([0, 0x04, 0, 0]))
    with rig_on("dbc") as rig, rig.bridge(max_error_frames=3) as bridge:
        bridge.step(0.2, 0.0)
        # Execute: a burst of error frames between episodes latches a fault; then the next
        # episode's recovery, with the base clear where it stands
        for _ in range(4):
            rig.inject(crtl)
        deadline = time.monotonic() + 5
        while bridge.status.state != "fault" and time.monotonic() < deadline:
            time.sleep(0.01)
        with pytest.raises(BridgeError, match="error frames"):
            bridge.recover()
        after = bridge.status
    # Assert: recovery failed with the fault, and the operator still reads it
    assert after.state == "fault" and "error frames" in after.detail


def test_a_bridge_that_never_hears_its_base_says_what_it_waited_for() -> None:
    # Prepare: a bus with nobody on it
    channel = f"fedrl-nobody-{time.monotonic_ns()}"
    with (
        CanBridge(interface="virtual", channel=channel, startup_timeout=0.3) as bridge,
        pytest.raises(BridgeTimeoutError) as err,
    ):
        # Execute
        bridge.state()
    # Assert: the error names the startup timeout it waited, not odom_timeout (or None)
    message = str(err.value)
    assert "startup_timeout=0.3 s" in message and "no odometry" in message
    assert "odom_timeout" not in message and "None" not in message


def test_an_emergency_stop_released_over_a_fault_leaves_the_fault_showing() -> None:
    with rig_on("agilex") as rig, rig.bridge() as bridge:
        statuses: list[BridgeStatus] = []
        bridge.add_status_listener(statuses.append)
        bridge.step(0.3, 0.0)
        # Prepare: the base reports an exception: a fault, latched
        rig.base.fail(0x0108)
        with pytest.raises(BridgeError, match="0x0108"):
            for _ in range(5):
                bridge.step(0.3, 0.0)
        # Execute: someone hits the e-stop, then releases it (the base is still faulted)
        rig.base.press_estop()
        assert until(lambda: bridge._estop)
        rig.base.release_estop()
        assert until(lambda: not bridge._estop)
        time.sleep(0.1)  # (the status thread delivers the changes)
        after = bridge.status
        with pytest.raises(BridgeError, match="0x0108"):
            bridge.step(0.3, 0.0)
    # Assert: the operator reads the fault throughout, never "ok" over it
    assert after.state == "fault" and "0x0108" in after.detail
    states = [s.state for s in statuses]
    assert states[states.index("fault") :] == ["fault"], states


def test_an_emergency_stop_released_while_an_operator_is_needed_still_asks_for_one() -> None:
    # Prepare: a base stuck in a gap that backing off cannot get it out of
    with stuck_in_a_gap("agilex") as (rig, bridge, statuses):
        result: list[Any] = []
        worker = threading.Thread(target=lambda: result.append(bridge.recover()))
        worker.start()
        assert until(lambda: bridge.status.state == "operator_needed", timeout=30), statuses
        # Execute: the e-stop is pressed and released while the bridge waits for a person
        rig.base.press_estop()
        assert until(lambda: bridge.status.state == "estop")
        rig.base.release_estop()
        assert until(lambda: not bridge._estop)
        time.sleep(0.3)
        asking = bridge.status
        still_waiting = worker.is_alive()
        # ... and then the operator carries the base clear
        rig.base.place(0.0, 0.0, 0.0)
        worker.join(timeout=10)
    # Assert: after the release it still asked for an operator (it was waiting for one), and
    # said "ok" only once the base was clear
    assert still_waiting
    assert asking.state == "operator_needed" and "an operator must move it clear" in asking.detail
    assert result and statuses[-1].state == "ok"
    states = [s.state for s in statuses]
    released = states.index("estop") + 1
    assert states[released:] == ["operator_needed", "ok"], states
