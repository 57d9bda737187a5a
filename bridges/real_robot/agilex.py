"""Profile ``agilex``: AgileX UGV protocol v2 (Scout, Scout Mini, Tracer, Hunter, Ranger Mini).

Source: the frame layouts and IDs of westonrobot/ugv_sdk, ``src/protocol_v2/agilex_protocol_v2.h``
(``MotionCommandFrame``, ``SystemStateFrame``, ``MotionStateFrame``, ``OdometryFrame``,
``ControlModeConfigFrame``) and the scalings of its ``agilex_msg_parser_v2.c``; the vehicle
states and control modes of its ``agilex_types.h`` (the newer enum: 0 standby, 1 CAN, 2 UART,
3 remote control); the start-up and watchdog behaviour of ``agilex_base.cpp``
(``EnableCommandedMode()`` sends 0x421 before any motion; a command thread re-sends 0x111
periodically, and the base stops when motion commands stop coming, about 0.5 s). Units of the
0x311 odometers (millimetres) and of the 0x331 bumper byte are from AgileX's user manuals
(Scout 2.0, Scout Mini, protocol v2 chapter) as we read them; check them on a new model.

Every multi-byte field is big-endian (the SDK's ``struct16_t`` / ``struct32_t`` put the high
byte first). What the bridge uses, all 8-byte standard frames:

======  ==========================================  ============================================
ID      frame                                       use
======  ==========================================  ============================================
0x421   control mode config: byte 0 = 0x01          sent at start and whenever the base reports
        (CAN command mode)                          standby (not while the remote holds it)
0x111   motion command: int16 linear (mm/s),        streamed at ``command_rate`` (default 50 Hz,
        int16 angular (0.001 rad/s), 0, 0           at least 10 Hz)
0x211   system state: vehicle state (0 normal,      e-stop -> held still (``EmergencyStopError``);
        1 e-stop, 2 exception), control mode,       exception, remote control, UART -> fault;
        uint16 battery (0.1 V), uint16 error bits,  missing or stale -> stop, episode interrupted
        count
0x221   motion state: int16 linear (mm/s), int16    the twist of each state (and the heading's
        angular (0.001 rad/s)                       rate when ``track_width`` is 0)
0x311   odometry: int32 left, int32 right wheel     the pose: integrated from the odometers'
        odometer (mm)                               change, wrap-around handled
0x331   safety bumper: byte 0 non-zero while        contact (bases with the bumper option)
        triggered
======  ==========================================  ============================================

Commands are rounded to the nearest unit (the SDK truncates: at most 1 mm/s apart).
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import can

from bridges.options import check_field_types, require
from bridges.real_robot.odometry import Counter, WheelOdometry
from bridges.real_robot.profile import MalformedFrame, Odometry, Profile, ProfileOptions

log = logging.getLogger("bridges")

MOTION_COMMAND = 0x111
SYSTEM_STATE = 0x211
MOTION_STATE = 0x221
ODOMETRY = 0x311
BUMPER = 0x331
CONTROL_MODE_CONFIG = 0x421

VEHICLE_NORMAL, VEHICLE_ESTOP, VEHICLE_EXCEPTION = 0, 1, 2
MODE_STANDBY, MODE_CAN, MODE_UART, MODE_RC = 0, 1, 2, 3
MODE_NAMES = {
    MODE_STANDBY: "standby",
    MODE_CAN: "CAN",
    MODE_UART: "UART",
    MODE_RC: "remote control",
}

ERROR_BITS = {
    0x0001: "battery fault",
    0x0002: "battery low",
    0x0004: "remote control signal lost",
    0x0008: "motor 1 communication",
    0x0010: "motor 2 communication",
    0x0020: "motor 3 communication",
    0x0040: "motor 4 communication",
    0x0080: "steering encoder",
    0x0100: "motor driver",
    0x0200: "high-level communication",
}
"""Bits of the 0x211 error code (``SYSTEM_ERROR_*_MASK`` in the SDK's agilex_message.h)."""

RESELECT_INTERVAL = 0.2
"""Seconds between two selections of CAN command mode while the base reports standby."""

_INT16 = (-32768, 32767)


def _int16(value: float) -> int:
    return min(max(round(value), _INT16[0]), _INT16[1])


def encode_motion_command(linear: float, angular: float) -> bytes:
    """0x111: linear m/s and angular rad/s as big-endian int16 in mm/s and 0.001 rad/s, then
    lateral velocity and steering angle (zero on a differential base)."""
    return struct.pack(">hhhh", _int16(linear * 1000), _int16(angular * 1000), 0, 0)


def encode_mode_select(mode: int = MODE_CAN) -> bytes:
    """0x421: select a control mode (0x01: CAN command mode)."""
    return bytes([mode, 0, 0, 0, 0, 0, 0, 0])


@dataclass(frozen=True, kw_only=True, slots=True)
class SystemState:
    """A decoded 0x211 frame."""

    vehicle_state: int
    control_mode: int
    battery_voltage: float
    """Volts."""
    error_code: int
    count: int


def _need(data: bytes | bytearray, n: int, what: str) -> bytes:
    if len(data) < n:
        raise MalformedFrame(f"{what} frame of {len(data)} bytes, expected {n}")
    return bytes(data[:n])


def decode_system_state(data: bytes | bytearray) -> SystemState:
    vehicle, mode, battery, error, _, count = struct.unpack(
        ">BBHHBB", _need(data, 8, "system state (0x211)")
    )
    return SystemState(
        vehicle_state=vehicle,
        control_mode=mode,
        battery_voltage=battery / 10.0,
        error_code=error,
        count=count,
    )


def encode_system_state(state: SystemState) -> bytes:
    return struct.pack(
        ">BBHHBB",
        state.vehicle_state,
        state.control_mode,
        round(state.battery_voltage * 10),
        state.error_code,
        0,
        state.count % 256,
    )


def decode_motion_state(data: bytes | bytearray) -> tuple[float, float]:
    """0x221: (linear m/s, angular rad/s)."""
    linear, angular, _, _ = struct.unpack(">hhhh", _need(data, 8, "motion state (0x221)"))
    return linear / 1000.0, angular / 1000.0


encode_motion_state = encode_motion_command  # the same layout, base -> host


def decode_odometry(data: bytes | bytearray) -> tuple[int, int]:
    """0x311: the (left, right) wheel odometers, millimetres (raw int32)."""
    left, right = struct.unpack(">ii", _need(data, 8, "odometry (0x311)"))
    return left, right


def encode_odometry(left_mm: int, right_mm: int) -> bytes:
    """0x311 from the odometers, wrapped around as the base's int32 counters are."""
    return struct.pack(">ii", _int32(left_mm), _int32(right_mm))


def _int32(value: int) -> int:
    return (value + 2**31) % 2**32 - 2**31


def decode_bumper(data: bytes | bytearray) -> bool:
    """0x331: whether the safety bumper is triggered."""
    return _need(data, 1, "safety bumper (0x331)")[0] != 0


def describe_errors(code: int) -> str:
    """The 0x211 error bits in words (``"none"`` when clear)."""
    names = [name for bit, name in ERROR_BITS.items() if code & bit]
    unknown = code & ~sum(ERROR_BITS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:04X}")
    return ", ".join(names) or "none"


@dataclass(frozen=True, kw_only=True)
class AgilexOptions(ProfileOptions):
    """Keys of ``[bridge]`` for ``profile = "agilex"``."""

    track_width: float = 0.0
    """Distance between the left and right wheels, metres, for the heading from the wheel
    odometers (0x311). 0 (default): the heading integrates the base's own measured yaw rate
    (0x221), which suits skid-steer bases (Scout, Scout Mini) whose effective track width
    differs from the geometric one; the distance travelled always comes from the odometers."""

    def __post_init__(self) -> None:
        check_field_types(self)
        require(
            math.isfinite(self.track_width) and self.track_width >= 0,
            "track_width",
            "must be a finite number >= 0",
            self.track_width,
        )


class AgilexProfile(Profile):
    """AgileX UGV protocol v2 (see the module docstring)."""

    name = "agilex"
    options = AgilexOptions
    default_rate = 50.0
    min_rate = 10.0

    def __init__(self, options: Any, link: Any, *, odom_timeout: float) -> None:
        super().__init__(options, link, odom_timeout=odom_timeout)
        opts: AgilexOptions = options
        mm = Counter(metres_per_count=0.001, bits=32)
        self._odometry = WheelOdometry(mm, mm, track_width=opts.track_width or None)
        self.system: SystemState | None = None
        """The latest 0x211 (battery voltage, error bits, control mode), ``None`` before one."""
        self._system_at = -math.inf
        self._twist = (0.0, 0.0)
        self._twist_at = -math.inf
        self._odo_stamp: float | None = None
        self._selected_at = -math.inf
        self.selections = 0
        """How often CAN command mode was selected (0x421 sent)."""
        self._ready = threading.Event()

    @property
    def source(self) -> str:
        return "0x311 odometry + 0x221 motion state frames"

    def start(self) -> None:
        """Select CAN command mode and wait up to ``odom_timeout`` for the base to report it
        (a base that does not is left to the feedback checks: steps say what is missing)."""
        self._select("start")
        self._ready.wait(self.odom_timeout)

    def _select(self, why: str) -> None:
        self._selected_at = time.monotonic()
        self.selections += 1
        log.info("can: selecting CAN command mode (0x421) on the AgileX base (%s)", why)
        try:
            self.link.send(
                can.Message(
                    arbitration_id=CONTROL_MODE_CONFIG,
                    data=encode_mode_select(),
                    is_extended_id=False,
                )
            )
        except can.CanError as exc:  # the command stream's sends report the bus's state
            log.warning("can: could not select CAN command mode: %s", exc)

    def command(self, linear: float, angular: float) -> list[can.Message]:
        data = encode_motion_command(linear, angular)
        return [can.Message(arbitration_id=MOTION_COMMAND, data=data, is_extended_id=False)]

    def on_frame(self, msg: can.Message) -> None:
        if msg.is_extended_id:
            return
        fid = msg.arbitration_id
        if fid == SYSTEM_STATE:
            self._on_system(decode_system_state(msg.data))
        elif fid == MOTION_STATE:
            self._twist = decode_motion_state(msg.data)
            self._twist_at = time.monotonic()
        elif fid == ODOMETRY:
            self._on_odometry(*decode_odometry(msg.data), float(msg.timestamp))
        elif fid == BUMPER:
            self.link.contact(decode_bumper(msg.data))

    def _on_system(self, state: SystemState) -> None:
        if state.vehicle_state not in (VEHICLE_NORMAL, VEHICLE_ESTOP, VEHICLE_EXCEPTION):
            raise MalformedFrame(f"system state: unknown vehicle state {state.vehicle_state}")
        if state.control_mode not in MODE_NAMES:
            raise MalformedFrame(f"system state: unknown control mode {state.control_mode}")
        first = self.system is None
        self.system, self._system_at = state, time.monotonic()
        if first:
            log.info(
                "can: AgileX base: %s, battery %.1f V, errors: %s",
                MODE_NAMES[state.control_mode],
                state.battery_voltage,
                describe_errors(state.error_code),
            )
        if state.vehicle_state == VEHICLE_EXCEPTION:
            self.link.fault(
                f"the AgileX base reports an exception (error code 0x{state.error_code:04X}: "
                f"{describe_errors(state.error_code)}, battery {state.battery_voltage:.1f} V); "
                "it keeps it until it is power-cycled"
            )
            return
        self.link.estop(state.vehicle_state == VEHICLE_ESTOP)
        if state.control_mode == MODE_CAN:
            self._ready.set()
        elif state.control_mode == MODE_RC:
            self.link.fault(
                "the remote control took over the AgileX base (control mode: remote control has "
                "priority over CAN): switch the remote control off, then start the robot again"
            )
        elif state.control_mode == MODE_UART:
            self.link.fault("another controller drives the AgileX base (control mode UART)")
        elif (
            state.control_mode == MODE_STANDBY
            and state.vehicle_state == VEHICLE_NORMAL
            and time.monotonic() - self._selected_at >= RESELECT_INTERVAL
        ):
            self._select("the base left CAN command mode")

    def _on_odometry(self, left: int, right: int, stamp: float) -> None:
        dt = 0.0 if self._odo_stamp is None else max(0.0, stamp - self._odo_stamp)
        self._odo_stamp = stamp
        linear, angular = self._twist
        pose = self._odometry.update(left, right, yaw_rate=angular, dt=dt)
        self.link.odometry(
            Odometry(x=pose.x, y=pose.y, yaw=pose.yaw, linear=linear, angular=angular, stamp=stamp)
        )

    def stale(self, now: float) -> str | None:
        for what, at in (
            ("system state (0x211)", self._system_at),
            ("motion state (0x221)", self._twist_at),
        ):
            if at == -math.inf:
                return f"no {what} frames"
            if now - at > self.odom_timeout:
                return f"{what} {now - at:.2f} s old"
        mode = self.system.control_mode if self.system is not None else MODE_STANDBY
        if mode != MODE_CAN:
            return (
                f"the AgileX base is not in CAN command mode (control mode {MODE_NAMES[mode]}): "
                "selecting it again"
            )
        return None
