"""Profile agilex: frames against bytes worked out by hand from the AgileX protocol v2
(westonrobot/ugv_sdk agilex_protocol_v2.h: big-endian fields, mm/s and 0.001 rad/s), the
conformance suite on the stand-in base, and what the base's states do to the bridge."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

pytest.importorskip("can")
pytest.importorskip("cantools")

import can
from can_rig import PERIOD, rig_on, until
from conformance import BridgeConformance

from bridges import BridgeError
from bridges.real_robot import CanBridge
from bridges.real_robot import agilex as ax
from bridges.real_robot.sim_agilex import SimAgilexBase
from fedclient.task import NavigationEnv, TimeLimit

# -- frames, by hand ---------------------------------------------------------------------------


def test_motion_command_bytes() -> None:
    # 0.5 m/s = 500 mm/s = 0x01F4; -1.2 rad/s = -1200 = 0x10000 - 1200 = 0xFB50; both
    # big-endian, then lateral velocity and steering angle 0
    assert ax.encode_motion_command(0.5, -1.2) == bytes.fromhex("01F4 FB50 0000 0000")
    # rounded to the nearest unit and clipped to int16: 0.0004 -> 0, 40 m/s -> 32767 = 0x7FFF
    assert ax.encode_motion_command(0.0004, 40.0) == bytes.fromhex("0000 7FFF 0000 0000")
    assert ax.encode_mode_select() == bytes.fromhex("01 00 00 00 00 00 00 00")


def test_feedback_frames_decode_from_hand_made_bytes() -> None:
    # 0x211: normal (00), CAN mode (01), battery 0x00FC = 252 -> 25.2 V, error code 0x0108
    # (motor 1 communication 0x0008 + motor driver 0x0100), reserved, count 0x2A = 42
    state = ax.decode_system_state(bytes.fromhex("00 01 00FC 0108 00 2A"))
    assert state == ax.SystemState(
        vehicle_state=0, control_mode=1, battery_voltage=25.2, error_code=0x0108, count=42
    )
    assert ax.describe_errors(0x0108) == "motor 1 communication, motor driver"
    # and the encoder the stand-in uses writes exactly those bytes
    assert ax.encode_system_state(state) == bytes.fromhex("00 01 00FC 0108 00 2A")
    # 0x221: 0xFE0C = -500 mm/s -> -0.5 m/s; 0x00C8 = 200 -> 0.2 rad/s
    assert ax.decode_motion_state(bytes.fromhex("FE0C 00C8 0000 0000")) == (-0.5, 0.2)
    # 0x311: left 0x000003E8 = 1000 mm, right 0xFFFFFC18 = -1000 mm
    assert ax.decode_odometry(bytes.fromhex("000003E8 FFFFFC18")) == (1000, -1000)
    assert ax.encode_odometry(2**31, -1) == bytes.fromhex("80000000 FFFFFFFF")  # wraps
    assert ax.decode_bumper(bytes.fromhex("01 00 00 00 00 00 00 00"))
    with pytest.raises(ValueError, match="2 bytes, expected 8"):
        ax.decode_system_state(b"\x00\x01")


def test_the_bridge_selects_can_mode_then_streams_those_bytes() -> None:
    with rig_on("agilex") as rig, rig.bridge() as bridge:
        bridge.step(0.5, -1.2)
        frames = [m for _, m in list(rig.frames) if m.arbitration_id in (0x421, 0x111)]
    assert frames[0].arbitration_id == 0x421 and bytes(frames[0].data) == bytes.fromhex(
        "0100000000000000"
    )
    assert bytes.fromhex("01F4FB5000000000") in {bytes(m.data) for m in frames[1:]}
    assert all(len(m.data) == 8 and not m.is_extended_id for m in frames)


# -- the bridge on the stand-in ----------------------------------------------------------------


class TestAgilexConformance(BridgeConformance):
    @pytest.fixture
    def bridge(self) -> Iterator[CanBridge]:
        with rig_on("agilex", cmd_timeout=0.5) as rig, rig.bridge() as b:
            yield b


def test_the_standin_ignores_motion_until_can_mode_and_stops_after_its_own_timeout() -> None:
    # Prepare: the stand-in with its own 0.5 s timeout, driven frame by frame (no bridge)
    bus = can.Bus(interface="virtual", channel="fedrl-agilex-standin")
    base = SimAgilexBase(can.Bus(interface="virtual", channel="fedrl-agilex-standin"), rate=100.0)
    base.start()
    motion = can.Message(arbitration_id=0x111, data=ax.encode_motion_command(0.5, 0.0),
                         is_extended_id=False)  # fmt: skip
    try:
        for _ in range(10):  # 0.2 s of commands in standby
            bus.send(motion)
            time.sleep(0.02)
        until(lambda: base.ignored >= 10)  # (the stand-in's thread takes them in its time)
        standby_x, ignored = base.state.x, base.ignored
        bus.send(can.Message(arbitration_id=0x421, data=ax.encode_mode_select(),
                             is_extended_id=False))  # fmt: skip
        for _ in range(10):
            bus.send(motion)
            time.sleep(0.02)
        last = time.monotonic()
        time.sleep(0.3)
        still_moving = base.state.linear
        # (its timeout counts from when its thread took the last command: bounded)
        stopped = until(lambda: base.state.linear == 0.0)
        stopped_after = time.monotonic() - last
    finally:
        base.stop()
        bus.shutdown()
    assert standby_x == 0.0 and ignored == 10
    assert base.mode == ax.MODE_CAN
    assert still_moving == pytest.approx(0.5) and stopped
    assert stopped_after > 0.5 - 0.05  # (the last command was sent 20 ms before ``last``)


def test_an_estop_holds_the_base_and_the_next_episode_waits_for_its_release() -> None:
    with rig_on("agilex") as rig, rig.bridge(operator_wait=10.0) as bridge:
        env = TimeLimit(NavigationEnv(bridge, config={"control_period": PERIOD}), 50)
        env.reset(options={"target": (-1.5, -1.5)})
        env.step(0)
        # Execute: someone presses the e-stop
        rig.base.press_estop()
        pressed = time.monotonic()
        result = None
        for _ in range(10):
            result = env.step(0)
            if result[3]:
                break
        zero_at = rig.first_zero_after(pressed)
        status = bridge.status
        # the next episode's reset waits; release it after 0.5 s
        reset_at = time.monotonic()
        threading.Timer(0.5, rig.base.release_estop).start()
        env.reset(options={"target": (-1.5, -1.5)})
        waited = time.monotonic() - reset_at
        after = env.step(0)
        env.close()
    assert result is not None and result[4]["interruption"] == "estop"
    assert zero_at - pressed <= 0.15
    assert status.state == "estop"
    assert waited >= 0.45 and not after[3]


@pytest.mark.parametrize(
    ("act", "message"),
    [
        (lambda b: b.fail(0x0108), r"exception \(error code 0x0108: motor 1 communication"),
        (lambda b: b.take_remote(), "remote control took over"),
    ],
    ids=["exception", "remote-control"],
)
def test_an_exception_or_the_remote_control_is_a_fault(act: object, message: str) -> None:
    with rig_on("agilex") as rig, rig.bridge() as bridge:
        for _ in range(3):
            bridge.step(0.3, 0.0)
        selections = bridge.profile.selections  # type: ignore[attr-defined]
        hit = time.monotonic()
        act(rig.base)  # type: ignore[operator]
        with pytest.raises(BridgeError, match=message):
            for _ in range(5):
                bridge.step(0.3, 0.0)
        zero_at = rig.first_zero_after(hit)
        time.sleep(0.4)
        reselected = bridge.profile.selections - selections  # type: ignore[attr-defined]
    assert zero_at - hit <= 0.2
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))
    assert reselected == 0  # never fights the remote control for the base


def test_can_mode_is_selected_again_when_the_base_leaves_it() -> None:
    with rig_on("agilex") as rig, rig.bridge() as bridge:
        bridge.step(0.3, 0.0)
        # Execute: the base drops to standby (as after its own timeout on some firmware)
        rig.base.leave_can_mode()
        states = [bridge.step(0.3, 0.0) for _ in range(6)]
    # Assert: selected again by the bridge, and driving went on
    assert bridge.profile.selections >= 2  # type: ignore[attr-defined]
    assert rig.base.mode == ax.MODE_CAN
    assert states[-1].x - states[0].x > 0.05
