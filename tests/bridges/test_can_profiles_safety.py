"""Motion safety of every CAN profile on a real python-can bus (the virtual interface, in one
process). The stand-ins' own command timeouts are off, so whatever stops a base is the
bridge; a recorder on the bus decodes every command frame back into a twist."""

from __future__ import annotations

import itertools
import statistics
import threading
import time

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")
pytest.importorskip("canopen")

import can
from can_rig import PERIOD, rig_on

from bridges import BridgeError, FeedbackLostError
from bridges.real_robot import default_dbc
from bridges.real_robot.dbc import load_frames
from fedclient.task import NavigationEnv, TimeLimit

ALL = ["dbc", "agilex", "cia402"]
RATES = {"dbc": 20.0, "agilex": 50.0, "cia402": 20.0}


@pytest.mark.parametrize("kind", ALL)
def test_commands_stream_at_the_profiles_rate_and_stop_when_nobody_drives(kind: str) -> None:
    with rig_on(kind) as rig, rig.bridge() as bridge:
        bridge.state()
        started = time.monotonic()
        for _ in range(8):
            bridge.step(0.4, 0.0)
        stopped = time.monotonic()
        zero_at = rig.first_zero_after(stopped)
        time.sleep(0.3)
        x_then = rig.base.state.x
        time.sleep(0.2)
        x_later = rig.base.state.x
    # Assert: the profile's default rate while driving (dbc 20 Hz, AgileX 50 Hz, CiA 402 20 Hz)
    driving = rig.since(started + 0.02, stopped)
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(driving)]
    assert statistics.median(gaps) == pytest.approx(1 / RATES[kind], rel=0.3)
    assert all(v == pytest.approx(0.4, abs=1e-3) and abs(w) < 1e-3 for _, v, w in driving)
    # zero within one period of the last step, zero from then on, and the base stands still
    assert zero_at - stopped <= PERIOD + 0.05
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))
    assert x_then == x_later and x_then > 0.2


@pytest.mark.parametrize("kind", ALL)
def test_lost_feedback_stops_the_base_and_truncates_the_episode(kind: str) -> None:
    with rig_on(kind) as rig, rig.bridge(odom_timeout=0.3) as bridge:
        env = TimeLimit(NavigationEnv(bridge, config={"control_period": PERIOD}), 50)
        env.reset(options={"target": (-1.5, -1.5)})
        env.step(1)
        # Execute: the base stops answering (its odometry frames stop)
        rig.base.stop()
        lost = time.monotonic()
        result = env.step(1)
        zero_at = rig.first_zero_after(lost)
        env.close()
    # Assert
    assert result[3] and result[4]["interruption"] == "feedback_lost"
    assert "odom_timeout" in result[4]["message"]
    assert zero_at - lost <= 0.3 + 0.15
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))


def test_odometry_the_base_sent_before_the_command_is_not_the_steps_result() -> None:
    # Prepare: the base stops answering; a frame it sent before the next step's command (so
    # stamped then by the bus) reaches the bridge only during that step, as when the receive
    # thread runs late on a busy computer
    _, pose, motion = load_frames(default_dbc(), "Command", "Pose", "Motion")
    with rig_on("dbc") as rig, rig.bridge(odom_timeout=0.3) as bridge:
        late = can.Bus(interface="virtual", channel=rig.channel, preserve_timestamps=True)
        bridge.step(0.0, 0.0)
        rig.base.stop()
        st, counter = rig.base.state, rig.base._counter
        stamped = time.time()

        def deliver() -> None:
            for frame, values in (
                (pose, {"x": st.x, "y": st.y}),
                (motion, {"yaw": st.yaw, "linear": 0.0, "angular": 0.0, "contact": 0,
                          "counter": (counter + 1) % 256}),
            ):  # fmt: skip
                late.send(can.Message(arbitration_id=frame.frame_id, data=frame.encode(values),
                                      is_extended_id=False, timestamp=stamped))  # fmt: skip

        time.sleep(0.05)
        timer = threading.Timer(0.02, deliver)
        timer.start()
        # Execute / Assert: the step does not take that frame for odometry after its command
        try:
            with pytest.raises(FeedbackLostError, match="odom_timeout"):
                bridge.step(0.0, 0.0)
        finally:
            timer.join()
            late.shutdown()


@pytest.mark.parametrize("kind", ALL)
def test_a_malformed_frame_is_counted_and_driving_goes_on(kind: str) -> None:
    with rig_on(kind) as rig, rig.bridge() as bridge:
        bridge.step(0.0, 0.0)
        # Execute: a 2-byte frame on the ID that carries odometry (the receive thread used to
        # die on one), then drive on
        rig.inject(can.Message(arbitration_id=rig.kind.odometry_id, data=b"\x01\x02",
                               is_extended_id=False))  # fmt: skip
        time.sleep(0.05)
        states = [bridge.step(0.4, 0.0) for _ in range(4)]
    # Assert: rejected and counted, and odometry kept coming (the base moved)
    assert bridge.frames_rejected >= 1
    assert states[-1].x - states[0].x > 0.05
    assert bridge.status.state == "closed"


@pytest.mark.parametrize("kind", ALL)
def test_bus_off_stops_the_base_and_fails_every_step(kind: str) -> None:
    with rig_on(kind) as rig, rig.bridge() as bridge:
        for _ in range(3):
            bridge.step(0.3, 0.0)
        # Execute: the controller reports bus-off (SocketCAN error class 0x40) mid-step
        hit = time.monotonic()
        rig.inject(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)))
        with pytest.raises(BridgeError, match="bus-off"):
            bridge.step(0.3, 0.0)
        zero_at = rig.first_zero_after(hit)
        status = bridge.status
        with pytest.raises(BridgeError, match="bus-off"):
            bridge.step(0.3, 0.0)
        time.sleep(0.3)
    # Assert: zero at once and from then on, and the operator sees why
    assert zero_at - hit <= 0.15
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))
    assert status.state == "fault" and "bus-off" in status.detail
