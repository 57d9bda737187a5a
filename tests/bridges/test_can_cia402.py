"""Profile cia402: the CiA 402 state machine and frames against values worked out by hand from
the standard (statusword table, controlword commands, SDO expedited downloads, RPDO layout),
the conformance suite on the stand-in drives, faults, heartbeat loss, and the stand-in as a
separate process over udp_multicast inside a private network namespace."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytest.importorskip("can")
pytest.importorskip("canopen")

import can
from can_rig import CIA402, PERIOD, rig_on
from conformance import BridgeConformance

from bridges import BridgeError, BridgeTimeoutError
from bridges.real_robot import CanBridge, ds402
from bridges.real_robot.cia402 import encode_rpdo1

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


def test_the_bridge_configures_enables_and_drives_with_those_bytes() -> None:
    with rig_on("cia402") as rig, rig.bridge() as bridge:
        bridge.step(0.5, 0.0)
        time.sleep(0.05)
        frames = [m for _, m in list(rig.frames)]
    # NMT (COB-ID 0): enter pre-operational 0x80, then start 0x01, per node
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == 0]
    assert nmt[:4] == [b"\x80\x01", b"\x80\x02", b"\x01\x01", b"\x01\x02"]
    # SDO expedited download (ccs 1, e=1, s=1, n = 4 - size): 1 byte -> 0x2F, 2 bytes -> 0x2B;
    # index little-endian, sub-index, data little-endian padded to 4 bytes
    assert _sdo_download(frames, 1, 0x6060) == bytes.fromhex("2F 6060 00 03000000")
    assert _sdo_download(frames, 2, 0x1017) == bytes.fromhex("2B 1710 00 64000000")  # 100 ms
    # SYNC: COB-ID 0x080, no data
    assert any(m.arbitration_id == 0x80 and len(m.data) == 0 for m in frames)
    # 0.5 m/s straight: each wheel 0.5 / (2 pi 0.1 m) rev/s x 10 (gear) x 4096 counts
    # = 32594.9 -> 32595 counts/s; the right motor is mirrored (-1)
    rpdo = {(m.arbitration_id, bytes(m.data)) for m in frames}
    assert (0x201, bytes.fromhex("0F00 537F0000")) in rpdo
    assert (0x202, bytes.fromhex("0F00 AD80FFFF")) in rpdo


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
        time.sleep(0.05)
        closed = [(d.state, d.node.nmt.state) for d in rig.base.drives]
    assert started == [ds402.OPERATION_ENABLED, ds402.OPERATION_ENABLED]
    assert closed == [(ds402.READY, "PRE-OPERATIONAL")] * 2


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
