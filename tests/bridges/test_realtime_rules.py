"""Rules every real-time bridge shares (``bridges/realtime.py``), on the dbc profile's stand-in
base over a real python-can bus (the virtual interface, in one process): what an operator
reads once a fault is latched between episodes, and what a bridge that never hears its base
says. (Recovery's drive back into the geofence stops short of obstacles by the ranges, which
only the ros2 bridge has: test_ros2_safety.py.)"""

from __future__ import annotations

import time

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can
from can_rig import rig_on

from bridges import BridgeError, BridgeTimeoutError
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
