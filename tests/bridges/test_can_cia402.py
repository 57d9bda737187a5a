"""Profile cia402: the CiA 402 state machine and frames against values worked out by hand from
the standard (statusword table, controlword commands, SDO expedited downloads, RPDO layout),
the conformance suite on the stand-in drives, faults, heartbeat loss, and the stand-in as a
separate process over udp_multicast inside a private network namespace."""

from __future__ import annotations

import json
import logging
import re
import shutil
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("can")
pytest.importorskip("canopen")

import can
from can_rig import CIA402, CIA402_SCALE, PERIOD, Rig, rig_on, until
from conformance import BridgeConformance

from bridges import BridgeError, BridgeTimeoutError
from bridges.options import build_options
from bridges.real_robot import CanBridge, ds402
from bridges.real_robot.cia402 import Cia402Options, Cia402Profile, encode_rpdo1
from bridges.real_robot.profile import Link

# -- the standard, by hand ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0250, ds402.SWITCH_ON_DISABLED),  # 0x50 & 0x4F = 0x40
        (0x0231, ds402.READY),  # 0x31 & 0x6F = 0x21
        (0x0233, ds402.SWITCHED_ON),  # 0x33 & 0x6F = 0x23
        (0x1637, ds402.OPERATION_ENABLED),  # 0x37 & 0x6F = 0x27, high bits ignored
        (0x0617, ds402.QUICK_STOP_ACTIVE),  # 0x17 & 0x6F = 0x07
        (0x0218, ds402.FAULT),  # 0x18 & 0x4F = 0x08
        (0x021F, ds402.FAULT_REACTION),  # 0x1F & 0x4F = 0x0F
        (0x0000, ds402.NOT_READY),
    ],
)
def test_statusword_states(statusword: int, state: str) -> None:
    assert ds402.drive_state(statusword) == state
    assert ds402.drive_state(ds402.statusword_of(state)) == state


def test_controlword_walks_the_state_machine() -> None:
    apply = ds402.apply_controlword
    # enable: shutdown 0x06 (2), switch on 0x07 (3), enable operation 0x0F (4)
    assert apply(ds402.SWITCH_ON_DISABLED, 0x06, 0x00) == ds402.READY
    assert apply(ds402.READY, 0x07, 0x06) == ds402.SWITCHED_ON
    assert apply(ds402.SWITCHED_ON, 0x0F, 0x07) == ds402.OPERATION_ENABLED
    # not allowed: switch on from SWITCH ON DISABLED stays
    assert apply(ds402.SWITCH_ON_DISABLED, 0x07, 0x00) == ds402.SWITCH_ON_DISABLED
    # quick stop 0x02 (11), disable voltage 0x00 (9), shutdown from OE (8)
    assert apply(ds402.OPERATION_ENABLED, 0x02, 0x0F) == ds402.QUICK_STOP_ACTIVE
    assert apply(ds402.OPERATION_ENABLED, 0x00, 0x0F) == ds402.SWITCH_ON_DISABLED
    assert apply(ds402.OPERATION_ENABLED, 0x06, 0x0F) == ds402.READY
    # fault reset acts on the rising edge of bit 7 only (15)
    assert apply(ds402.FAULT, 0x80, 0x00) == ds402.SWITCH_ON_DISABLED
    assert apply(ds402.FAULT, 0x80, 0x80) == ds402.FAULT
    assert apply(ds402.FAULT, 0x0F, 0x00) == ds402.FAULT
    # the enable sequence the bridge sends, from FAULT with bit 7 already high
    assert ds402.enable_step(ds402.FAULT, 0x80) == 0x00
    assert ds402.enable_step(ds402.FAULT, 0x00) == 0x80
    assert ds402.enable_step(ds402.OPERATION_ENABLED, 0x0F) is None


@pytest.mark.parametrize("code", range(9))
def test_enable_operation_leaves_quick_stop_active_only_for_codes_5_to_8(code: int) -> None:
    # transition 16 "if the quick stop option code is 5, 6, 7 or 8"; 0-4 go on to SWITCH ON
    # DISABLED by themselves, so enable operation finds nothing to act on
    after = ds402.apply_controlword(
        ds402.QUICK_STOP_ACTIVE, 0x0F, 0x02, quick_stop_option_code=code
    )
    assert after == (ds402.OPERATION_ENABLED if code >= 5 else ds402.QUICK_STOP_ACTIVE)


def test_rpdo1_bytes() -> None:
    # controlword 0x000F little-endian = 0F 00; 32595 = 0x00007F53 -> 53 7F 00 00;
    # -32595 = 0x100000000 - 32595 = 0xFFFF80AD -> AD 80 FF FF
    assert encode_rpdo1(0x000F, 32595) == bytes.fromhex("0F00 537F0000")
    assert encode_rpdo1(0x000F, -32595) == bytes.fromhex("0F00 AD80FFFF")


def _sdo_download(frames: list[can.Message], node: int, index: int) -> bytes:
    for m in frames:
        if m.arbitration_id == 0x600 + node and m.data[1:3] == index.to_bytes(2, "little"):
            return bytes(m.data)
    raise AssertionError(f"no SDO download of 0x{index:04X} to node {node}")


def _recorded(rig: Rig) -> set[tuple[int, bytes]]:
    return {(m.arbitration_id, bytes(m.data)) for _, m in list(rig.frames)}


def test_the_bridge_configures_enables_and_drives_with_those_bytes() -> None:
    # 0.5 m/s straight: each wheel 0.5 / (2 pi 0.1 m) rev/s x 10 (gear) x 4096 counts
    # = 32594.9 -> 32595 counts/s; the right motor is mirrored (-1)
    driving = {(0x201, bytes.fromhex("0F00 537F0000")), (0x202, bytes.fromhex("0F00 AD80FFFF"))}
    with rig_on("cia402") as rig, rig.bridge() as bridge:
        bridge.step(0.5, 0.0)
        until(lambda: driving <= _recorded(rig))  # (the recorder's thread, bounded)
        frames = [m for _, m in list(rig.frames)]
    # NMT (COB-ID 0): enter pre-operational 0x80, then start 0x01, per node
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == 0]
    assert nmt[:4] == [b"\x80\x01", b"\x80\x02", b"\x01\x01", b"\x01\x02"]
    # SDO expedited download (ccs 1, e=1, s=1, n = 4 - size): 1 byte -> 0x2F, 2 bytes -> 0x2B;
    # index little-endian, sub-index, data little-endian padded to 4 bytes
    assert _sdo_download(frames, 1, 0x6060) == bytes.fromhex("2F 6060 00 03000000")
    assert _sdo_download(frames, 2, 0x1017) == bytes.fromhex("2B 1710 00 64000000")  # 100 ms
    # quick stop option code 2 (i16, 2 bytes -> 0x2B) to 0x605A of both drives
    for node in (1, 2):
        assert _sdo_download(frames, node, 0x605A) == bytes.fromhex("2B 5A60 00 02000000")
    # SYNC: COB-ID 0x080, no data
    assert any(m.arbitration_id == 0x80 and len(m.data) == 0 for m in frames)
    rpdo = {(m.arbitration_id, bytes(m.data)) for m in frames}
    assert driving <= rpdo


# -- the bridge on the stand-in ----------------------------------------------------------------


class TestCia402Conformance(BridgeConformance):
    @pytest.fixture
    def bridge(self) -> Iterator[CanBridge]:
        with rig_on("cia402", cmd_timeout=0.5) as rig, rig.bridge() as b:
            yield b


def test_a_faulted_drive_is_reset_at_start_and_close_disables_both() -> None:
    with rig_on("cia402") as rig:
        rig.base.drives[0].fail(0x7500)  # communication fault, before the bridge starts
        with rig.bridge() as bridge:
            started = [d.state for d in rig.base.drives]
            bridge.step(0.2, 0.0)

        def closed() -> list[tuple[str, str]]:
            return [(d.state, d.node.nmt.state) for d in rig.base.drives]

        until(lambda: closed() == [(ds402.READY, "PRE-OPERATIONAL")] * 2)  # (their threads)
        after_close = closed()
    assert started == [ds402.OPERATION_ENABLED, ds402.OPERATION_ENABLED]
    assert after_close == [(ds402.READY, "PRE-OPERATIONAL")] * 2


def test_a_drive_fault_stops_the_base_and_fails_every_step() -> None:
    with rig_on("cia402") as rig, rig.bridge() as bridge:
        for _ in range(3):
            bridge.step(0.3, 0.0)
        hit = time.monotonic()
        rig.base.drives[1].fail(0x2310)  # continuous over-current
        with pytest.raises(BridgeError, match=r"drive right \(node 2\) is in FAULT"):
            for _ in range(5):
                bridge.step(0.3, 0.0)
        zero_at = rig.first_zero_after(hit)
        with pytest.raises(BridgeError, match="EMCY 0x2310"):
            bridge.step(0.3, 0.0)
        time.sleep(0.2)
    assert zero_at - hit <= 0.2
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))


def test_a_lost_heartbeat_stops_the_base_and_fails_every_step() -> None:
    with rig_on("cia402") as rig, rig.bridge(heartbeat_timeout=0.3) as bridge:
        for _ in range(3):
            bridge.step(0.3, 0.0)
        # Execute: the left drive's heartbeat stops (its PDOs go on)
        rig.base.drives[0].node.nmt.stop_heartbeat()
        lost = time.monotonic()
        with pytest.raises(BridgeError, match=r"drive left \(node 1\): no heartbeat for"):
            for _ in range(10):
                bridge.step(0.3, 0.0)
        zero_at = rig.first_zero_after(lost)
    # heartbeat_timeout, plus the supervisor's 50 ms and the last heartbeat's age
    assert zero_at - lost <= 0.3 + 0.1 + 0.1 + 0.1
    assert all(v == 0.0 and w == 0.0 for _, v, w in rig.since(zero_at))


def test_a_drive_that_restarts_is_a_fault() -> None:
    with rig_on("cia402") as rig, rig.bridge() as bridge:
        for _ in range(3):
            bridge.step(0.3, 0.0)
        # Execute: the right drive falls back to NMT pre-operational (as after a reboot)
        rig.base.drives[1].node.nmt.state = "PRE-OPERATIONAL"
        with pytest.raises(BridgeError, match=r"drive right \(node 2\) left NMT operational"):
            for _ in range(10):
                bridge.step(0.3, 0.0)


def test_no_drives_is_a_clear_error() -> None:
    started = time.monotonic()
    with pytest.raises(BridgeTimeoutError, match=r"drive left \(node 1\) does not answer SDO"):
        CanBridge(interface="virtual", channel="fedrl-no-drives", profile="cia402",
                  sdo_timeout=0.2, **CIA402)  # fmt: skip
    assert time.monotonic() - started < 2.0


def test_options_are_checked_with_the_key_named() -> None:
    with pytest.raises(ValueError, match="wheel_radius must be set for profile 'cia402'"):
        CanBridge(interface="virtual", channel="x", profile="cia402", track_width=0.4)
    with pytest.raises(ValueError, match="right_direction must be 1 or -1"):
        CanBridge(interface="virtual", channel="x", profile="cia402", right_direction=2, **CIA402)
    with pytest.raises(ValueError, match=r"unknown option 'dbc'.*of profile 'cia402'"):
        CanBridge(interface="virtual", channel="x", profile="cia402", dbc="a.dbc", **CIA402)
    with pytest.raises(ValueError, match="command_rate must be at least 10 Hz for profile"):
        CanBridge(interface="virtual", channel="x", profile="agilex", command_rate=5.0)
    with pytest.raises(ValueError, match="profile must be one of 'dbc', 'agilex', 'cia402'"):
        CanBridge(interface="virtual", channel="x", profile="kobuki")
    for bad in (9, 32767):
        with pytest.raises(ValueError, match="quick_stop_option_code must be a CiA 402 quick"):
            CanBridge(interface="virtual", channel="x", profile="cia402",
                      quick_stop_option_code=bad, **CIA402)  # fmt: skip
    with pytest.raises(ValueError, match="quick_stop_option_code must be an integer or one of"):
        CanBridge(interface="virtual", channel="x", profile="cia402",
                  quick_stop_option_code="drive", **CIA402)  # fmt: skip
    with pytest.raises(ValueError, match="stop_timeout must be a finite number > 0"):
        CanBridge(interface="virtual", channel="x", profile="cia402", stop_timeout=0, **CIA402)


# -- quick stop, close and failed starts ----------------------------------------------------------

STOP_RAMP = round(0.4 * CIA402_SCALE / 0.3)
"""Counts/s per second: a wheel at 0.4 m/s stands still after 0.3 s."""
STANDSTILL = 0.01 * CIA402_SCALE
"""Counts/s of a wheel at 0.01 m/s (below it, the bridge takes a wheel for standing)."""


def _rpdo1(rig: Rig, node: int, since: float) -> list[tuple[int, int]]:
    """(controlword, target velocity) of every RPDO1 to ``node`` recorded since ``since``."""
    return [
        struct.unpack("<Hi", bytes(m.data))
        for m in rig.frames_since(since, (0x200 + node,))
        if len(m.data) == 6
    ]


def _all_pre_operational(rig: Rig) -> Callable[[], bool]:
    return lambda: all(d.node.nmt.state == "PRE-OPERATIONAL" for d in rig.base.drives)


def test_a_drive_that_quick_stopped_by_itself_is_never_re_enabled() -> None:
    # Prepare: the left drive keeps its own quick stop option code 6 (brake on the quick-stop
    # ramp and stay in QUICK STOP ACTIVE, which enable operation leaves: transition 16)
    with rig_on("cia402") as rig:
        left = rig.base.drives[0]
        left.quick_stop_option = 6
        with rig.bridge(quick_stop_option_code="keep") as bridge:
            for _ in range(3):
                bridge.step(0.3, 0.0)
            # Execute: the emergency stop wired to its quick-stop input is pressed...
            left.quick_stop_input = True
            with pytest.raises(
                BridgeError,
                match=r"drive left \(node 1\) left OPERATION ENABLED \(now QUICK STOP ACTIVE\)",
            ):
                for _ in range(10):
                    bridge.step(0.3, 0.0)
            seen = time.monotonic()
            quick_stops = until(lambda: (ds402.CW_QUICK_STOP, 0) in _rpdo1(rig, 1, seen))
            # ...and released: from now on the drive acts on each controlword as it comes
            left.quick_stop_input = False
            released, rpdos = time.monotonic(), left.rpdos
            more = until(lambda: left.rpdos >= rpdos + 3)
            after = (left.state, left.speed, _rpdo1(rig, 1, released))
        kept = left.quick_stop_option
    # Assert: the bridge quick-stopped it from the report on, and it stayed stopped
    assert quick_stops and more and kept == 6
    assert after[:2] == (ds402.QUICK_STOP_ACTIVE, 0.0)
    assert after[2] and all(frame == (ds402.CW_QUICK_STOP, 0) for frame in after[2]), after[2]


def test_a_quick_stop_is_final_whether_or_not_the_bridge_saw_it_in_time() -> None:
    # Prepare: the left drive comes set to quick stop option code 6; the bridge writes its 2
    with rig_on("cia402") as rig:
        left = rig.base.drives[0]
        left.quick_stop_option = 6
        with rig.bridge() as bridge:
            for _ in range(3):
                bridge.step(0.3, 0.0)
            written = left.quick_stop_option
            # Execute: a short press of its emergency stop, released as soon as the drive
            # reacts: enable operation frames the bridge sent before it knew reach the drive
            # after the release
            left.quick_stop_input = True
            reacted = until(lambda: left.state != ds402.OPERATION_ENABLED)
            left.quick_stop_input = False
            rpdos = left.rpdos
            more = until(lambda: left.rpdos >= rpdos + 3)
            after = (left.state, left.speed)
            with pytest.raises(BridgeError, match=r"drive left \(node 1\) left OPERATION ENABLED"):
                for _ in range(10):
                    bridge.step(0.3, 0.0)
    # Assert: braked and switched off; nothing the bridge sent enabled it again
    assert written == 2 and reacted and more
    assert after == (ds402.SWITCH_ON_DISABLED, 0.0)


def test_a_drive_that_refuses_the_quick_stop_option_code_is_driven_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")
    with rig_on("cia402") as rig:
        right = rig.base.drives[1]
        right.quick_stop_option, right.quick_stop_options = 6, (5, 6)  # codes that stay only
        with rig.bridge() as bridge:
            first = bridge.step(0.3, 0.0)
            last = [bridge.step(0.3, 0.0) for _ in range(3)][-1]
    assert "drive right (node 2) refused quick stop option code 2 (0x605A)" in caplog.text
    assert last.x - first.x > 0.05
    assert [d.quick_stop_option for d in rig.base.drives] == [2, 6]


def test_close_switches_the_power_off_only_once_the_wheels_stand_still() -> None:
    # Prepare: drives that ramp down: 0.3 s from 0.4 m/s to a standstill
    with rig_on("cia402", deceleration=STOP_RAMP) as rig:
        with rig.bridge() as bridge:
            for _ in range(5):
                bridge.step(0.4, 0.0)
            turning = [abs(d.speed) for d in rig.base.drives]
            closing = time.monotonic()
        # Execute: close (above)
        took = time.monotonic() - closing
        done = until(_all_pre_operational(rig))
        states = [d.state for d in rig.base.drives]
        released = [d.released for d in rig.base.drives]
        sent = [cw for node in (1, 2) for cw, _ in _rpdo1(rig, node, closing)]
    # Assert: both power stages went off once, each with its wheel at a standstill
    assert turning == pytest.approx([0.4 * CIA402_SCALE] * 2, rel=0.01)
    assert done and states == [ds402.READY] * 2
    assert all(len(r) == 1 and abs(r[0]) < STANDSTILL for r in released), released
    assert ds402.CW_QUICK_STOP not in sent and ds402.CW_SHUTDOWN in sent
    assert took >= 0.25  # it waited for the ramp


def test_wheels_still_turning_at_stop_timeout_get_a_quick_stop_not_a_shutdown(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")
    # Prepare: a 5 s profile ramp, a 0.3 s quick-stop ramp
    slow = round(0.4 * CIA402_SCALE / 5.0)
    with rig_on("cia402", deceleration=slow, quick_stop_deceleration=STOP_RAMP) as rig:
        with rig.bridge(stop_timeout=0.3) as bridge:
            for _ in range(5):
                bridge.step(0.4, 0.0)
            closing = time.monotonic()
        took = time.monotonic() - closing
        # the drives brake under power, then switch off by themselves (option code 2)
        braked = until(lambda: all(d.state == ds402.SWITCH_ON_DISABLED for d in rig.base.drives))
        released = [d.released for d in rig.base.drives]
        sent = {node: [cw for cw, _ in _rpdo1(rig, node, closing)] for node in (1, 2)}
    assert took < 2.0  # not the 5 s ramp
    for label in ("left (node 1)", "right (node 2)"):
        assert re.search(
            rf"drive {re.escape(label)} still turns its wheel at 0\.\d+ m/s after "
            r"stop_timeout=0\.3 s: quick stop \(0x02\) instead of shutdown",
            caplog.text,
        ), caplog.text
    for node in (1, 2):
        assert sent[node][-1] == ds402.CW_QUICK_STOP and ds402.CW_SHUTDOWN not in sent[node]
    assert braked
    assert all(len(r) == 1 and abs(r[0]) < STANDSTILL for r in released), released


class _RefusingBus:
    """The bridge's bus, but frames that ``refuse`` picks fail as on a full transmit queue."""

    def __init__(self, bus: Any, refuse: Callable[[can.Message], bool]) -> None:
        self._bus, self._refuse = bus, refuse

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._refuse(msg):
            raise can.CanOperationError("Transmit buffer full")
        self._bus.send(msg, timeout=timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()


def test_a_failed_send_does_not_end_the_disable_sequence(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    caplog.set_level(logging.WARNING, logger="bridges")

    def refuse(msg: can.Message) -> bool:  # the left drive's shutdown, the right one's NMT
        data = bytes(msg.data)
        return (msg.arbitration_id, data[:2]) in ((0x201, b"\x06\x00"), (0x000, b"\x80\x02"))

    with rig_on("cia402") as rig:
        left, right = rig.base.drives
        with rig.bridge() as bridge:
            bridge.step(0.3, 0.0)
            monkeypatch.setattr(bridge, "_bus", _RefusingBus(bridge._bus, refuse))
        # Execute: close (above)
        done = until(
            lambda: left.node.nmt.state == "PRE-OPERATIONAL" and right.state == ds402.READY
        )
        after = [(d.state, d.node.nmt.state) for d in rig.base.drives]
    # Assert: every other step was taken; the two refused ones are logged
    assert done
    assert after == [(ds402.OPERATION_ENABLED, "PRE-OPERATIONAL"), (ds402.READY, "OPERATIONAL")]
    assert "shutdown to drive left (node 1) failed" in caplog.text
    assert "NMT pre-operational to drive right (node 2) failed" in caplog.text


def test_a_failed_start_disables_the_drive_it_had_enabled() -> None:
    with rig_on("cia402") as rig:
        left, right = rig.base.drives
        right.state = ds402.NOT_READY  # it never gets ready (its safe torque off input open)
        with pytest.raises(
            BridgeError,
            match=r"did not reach OPERATION ENABLED .*drive right \(node 2\): NOT READY TO SWITCH",
        ):
            rig.bridge(enable_timeout=0.5)
        enabled = struct.pack("<H", ds402.statusword_of(ds402.OPERATION_ENABLED))
        reached = any(m.data[:2] == enabled for m in rig.frames_since(0.0, (0x181,)))
        done = until(_all_pre_operational(rig))
        after = left.state
    assert reached  # the left drive was energised during the start
    assert done and after == ds402.READY


def test_a_drive_that_never_sent_a_heartbeat_is_named_so() -> None:
    with rig_on("cia402") as rig:
        rig.base.drives[0].heartbeats = False
        with (
            rig.bridge(heartbeat_timeout=0.3) as bridge,
            pytest.raises(
                BridgeError,
                match=r"drive left \(node 1\): no heartbeat \(heartbeat_timeout 0\.3 s\)",
            ),
        ):
            for _ in range(20):
                bridge.step(0.0, 0.0)


def test_missing_velocity_actual_says_for_how_long() -> None:
    with rig_on("cia402") as rig, rig.bridge(odom_timeout=0.3) as bridge:
        bridge.step(0.0, 0.0)
        later = bridge.profile.stale(time.monotonic() + 5.0)
    found = re.fullmatch(
        r"no velocity actual \(TPDO2\) from drive left \(node 1\) for (\d+\.\d\d) s "
        r"\(odom_timeout 0\.3 s\)",
        later or "",
    )
    assert found, later
    assert 5.0 <= float(found[1]) < 5.5


def test_velocity_actual_that_never_came_is_named_so() -> None:
    link = Link(
        send=lambda msg: None,
        odometry=lambda sample: None,
        contact=lambda pressed: None,
        estop=lambda engaged: None,
        fault=lambda problem: None,
    )
    options = build_options(Cia402Options, CIA402, owner="test")
    profile = Cia402Profile(options, link, odom_timeout=0.3)
    assert profile.stale(time.monotonic()) == (
        "no velocity actual (TPDO2, 0x281) from drive left (node 1) yet: does it send TPDO2 "
        "on SYNC?"
    )


_NETNS_SCRIPT = r"""
import json, subprocess, sys, time
sys.path[:0] = [{src!r}]
group = "239.74.163.9"
base = subprocess.Popen([sys.executable, "-m", "bridges.real_robot.sim_cia402",
                         "--channel", group, "--rate", "100"])
try:
    from bridges.real_robot import CanBridge
    from bridges import BridgeError
    deadline = time.monotonic() + 20
    while True:
        try:
            bridge = CanBridge(interface="udp_multicast", channel=group, period=0.1,
                               profile="cia402", **{options!r})
            break
        except BridgeError:
            if time.monotonic() > deadline: raise
    with bridge as b:
        b.state()
        states = [b.step(0.5, 0.0) for _ in range(6)]
    print(json.dumps({{"x": [s.x for s in states]}}))
finally:
    base.terminate(); base.wait(10)
"""


def test_the_drives_as_a_separate_process_over_udp_multicast(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip for a private network namespace")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {probe.stderr.decode()[-200:]}")
    script = tmp_path / "netns.py"
    src = str(Path(__file__).resolve().parents[2])
    script.write_text(_NETNS_SCRIPT.format(src=src, options=CIA402))
    result = subprocess.run(
        ["unshare", "-n", "sh", "-c",
         "ip link set lo up && ip route add 224.0.0.0/4 dev lo && "
         f'exec "{sys.executable}" "{script}"'],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    xs = json.loads(result.stdout.strip().splitlines()[-1])["x"]
    # 0.05 m per period once up to speed
    assert xs[-1] - xs[2] == pytest.approx(0.05 * 3, abs=0.04), xs
    assert PERIOD == 0.1
