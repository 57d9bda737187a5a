"""Profile ``cia402``: a differential base on two CiA 402 motor drives over CANopen (the common
home-built base), through the ``canopen`` library.

Start-up, for each drive (``left_node``, ``right_node``): NMT pre-operational; by SDO, modes
of operation 0x6060 = 3 (profile velocity), the producer heartbeat 0x1017
(``heartbeat_period``), RPDO1 = controlword 0x6040 + target velocity 0x60FF (event-driven, with
``drive_timeout`` as its deadline in 0x1400:05 where the drive supports it), TPDO1 =
statusword 0x6041 + position actual 0x6064 and TPDO2 = velocity actual 0x606C, both on SYNC;
the quick stop option code 0x605A (``quick_stop_option_code``, 2 unless ``"keep"``: a drive
that quick-stops, on a command or its own quick-stop input, brakes and ends in SWITCH ON
DISABLED, which enable operation does not leave; a drive that refuses it is used with a
warning); NMT start; SYNC at ``sync_rate``; then the controlword state machine to OPERATION
ENABLED (fault reset, shutdown, switch on, enable operation; ``enable_timeout``). All values
are little-endian, as CANopen sends them. A start that fails runs the disable sequence below.

Running: RPDO1 at ``command_rate``: to a drive whose last statusword says OPERATION ENABLED,
controlword 0x000F (enable operation) and its wheel's target velocity; to any other, quick stop
0x0002 and velocity 0: the bridge never re-enables a drive that left OPERATION ENABLED (that
is a fault, below; enabling again takes a new bridge). A command sent before the drive's next
TPDO1 reports such a change still carries 0x000F: the option code 2 above makes the drive
ignore it. Odometry integrates both drives' position actual values (wrap-around handled) with
``track_width``; the twist comes from their velocity actual values. Units: positions are
encoder counts (``encoder_resolution`` per motor revolution), velocities are
``velocity_resolution`` units per motor revolution per second (counts/s by default), the motor
turns ``gear_ratio`` times per wheel revolution, and ``left_direction`` / ``right_direction``
(+1 or -1) say which way of the motor drives the base forward (mirrored motors: one is -1).

Faults (the base is stopped, every step raises :class:`~bridges.BridgeError`): a drive in
FAULT (with its last EMCY code) or leaving OPERATION ENABLED, a drive leaving NMT operational
(a reboot), and a heartbeat older than ``heartbeat_timeout``.

Close (every step is tried, a failed one is logged): velocity 0 (with enable operation to a
drive in OPERATION ENABLED, quick stop to any other); wait up to ``stop_timeout`` for the
enabled drives' velocity actual, received after that, to be below 0.01 m/s; then shutdown
(0x06: READY TO SWITCH ON, the power stage off) to each drive at a standstill, and quick stop
to one whose wheel still turns (or that sent no velocity actual), so that it brakes on its
quick-stop ramp instead of coasting; SYNC stopped; NMT pre-operational.
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import can
import canopen
from canopen.emcy import EmcyError
from canopen.pdo import PdoMap
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from bridges.base import BridgeError, BridgeTimeoutError
from bridges.options import check_field_types, require, require_positive
from bridges.real_robot import ds402
from bridges.real_robot.odometry import Counter, WheelOdometry, body_twist, wheel_speeds
from bridges.real_robot.profile import MalformedFrame, Odometry, Profile, ProfileOptions

log = logging.getLogger("bridges")

NMT_OPERATIONAL = 5
NMT_NAMES = {0: "boot-up", 4: "stopped", 5: "operational", 127: "pre-operational"}
STANDSTILL = 0.01
"""m/s: a wheel slower than this stands still (its power stage may go off)."""


@dataclass(frozen=True, kw_only=True)
class Cia402Options(ProfileOptions):
    """Keys of ``[bridge]`` for ``profile = "cia402"`` (``wheel_radius`` and ``track_width``
    have no default: they must be measured)."""

    left_node: int = 1
    """CANopen node id of the left wheel's drive."""
    right_node: int = 2
    """CANopen node id of the right wheel's drive."""
    wheel_radius: float = 0.0
    """Radius of the driven wheels, metres."""
    track_width: float = 0.0
    """Distance between the left and right wheels' contact points, metres."""
    gear_ratio: float = 1.0
    """Motor revolutions per wheel revolution."""
    encoder_resolution: int = 4096
    """Position units (0x6064) per motor revolution."""
    velocity_resolution: float = 0.0
    """Velocity units (0x60FF, 0x606C) per motor revolution per second; 0: the same as
    ``encoder_resolution`` (counts/s, the CiA 402 default). 60 for a drive that works in
    rev/min."""
    left_direction: int = 1
    """+1 if a positive velocity of the left motor drives the base forward, else -1."""
    right_direction: int = -1
    """The same for the right motor (usually mounted mirrored: -1)."""
    sync_rate: float = 50.0
    """Hz of the SYNC the bridge sends: each one makes both drives report (the odometry rate)."""
    heartbeat_period: float = 0.1
    """Seconds between a drive's heartbeats (written to its 0x1017)."""
    heartbeat_timeout: float = 0.35
    """A drive whose heartbeat is older than this (seconds) is a fault."""
    drive_timeout: float = 0.5
    """Deadline of the drives' RPDO1 (0x1400:05), seconds: a drive that supports it stops by
    itself when commands stop coming (the base's own command timeout); 0 leaves it as it is."""
    enable_timeout: float = 2.0
    """Seconds to wait for both drives to reach OPERATION ENABLED at start."""
    stop_timeout: float = 1.0
    """Seconds ``close`` waits for both wheels to stand still (velocity actual) before it
    switches the drives' power stages off; a drive whose wheel still turns then gets a quick
    stop instead (it brakes on its own quick-stop ramp)."""
    quick_stop_option_code: int | Literal["keep"] = ds402.QS_DEFAULT
    """Written to the drives' 0x605A at start: how a drive quick-stops, by the bridge's
    command or by its own quick-stop input. 2 (CiA 402's default): brake on the quick-stop
    ramp, then SWITCH ON DISABLED, from which nothing the bridge sends re-enables it. 0-4 all
    end in SWITCH ON DISABLED (0 lets the motor coast); 5-8 stay in QUICK STOP ACTIVE, where an
    enable operation sent before the bridge saw the stop re-enables the drive; negative codes
    are the manufacturer's. ``"keep"`` leaves the drive's own setting. A drive that refuses the
    code is used with a warning."""
    sdo_timeout: float = 0.5
    """Seconds to wait for a drive's answer to one SDO request."""

    def __post_init__(self) -> None:
        check_field_types(self)
        for key in ("wheel_radius", "track_width"):
            require(
                getattr(self, key) > 0,
                key,
                "must be set for profile 'cia402' (measure it on the base, metres)",
                getattr(self, key),
            )
        for key in ("wheel_radius", "track_width", "gear_ratio", "sync_rate"):
            require_positive(key, getattr(self, key))
        for key in (
            "heartbeat_period",
            "heartbeat_timeout",
            "enable_timeout",
            "stop_timeout",
            "sdo_timeout",
        ):
            require_positive(key, getattr(self, key))
        code = self.quick_stop_option_code
        require(
            code == "keep" or -32768 <= code <= 8,
            "quick_stop_option_code",
            "must be a CiA 402 quick stop option code (0-8, or a manufacturer's -32768..-1) "
            "or 'keep'",
            code,
        )
        require(
            self.heartbeat_timeout > self.heartbeat_period,
            "heartbeat_timeout",
            f"must exceed heartbeat_period ({self.heartbeat_period})",
            self.heartbeat_timeout,
        )
        require(
            self.encoder_resolution >= 1,
            "encoder_resolution",
            "must be >= 1",
            self.encoder_resolution,
        )
        require(
            math.isfinite(self.velocity_resolution) and self.velocity_resolution >= 0,
            "velocity_resolution",
            "must be a finite number >= 0",
            self.velocity_resolution,
        )
        require(
            math.isfinite(self.drive_timeout) and 0 <= self.drive_timeout <= 65.535,
            "drive_timeout",
            "must be between 0 and 65.535 s",
            self.drive_timeout,
        )
        for key in ("left_direction", "right_direction"):
            require(getattr(self, key) in (1, -1), key, "must be 1 or -1", getattr(self, key))
        for key in ("left_node", "right_node"):
            require(
                1 <= getattr(self, key) <= 127, key, "must be a node id 1..127", getattr(self, key)
            )
        require(
            self.left_node != self.right_node,
            "right_node",
            "must differ from left_node",
            self.right_node,
        )

    @property
    def units_per_metre(self) -> float:
        """Position units per metre a wheel rolls (positive: the motor's positive sense)."""
        return self.encoder_resolution * self.gear_ratio / (2 * math.pi * self.wheel_radius)

    @property
    def velocity_units_per_metre(self) -> float:
        """Velocity units per m/s of a wheel."""
        per_rev = self.velocity_resolution or self.encoder_resolution
        return per_rev * self.gear_ratio / (2 * math.pi * self.wheel_radius)


@dataclass
class _Drive:
    """What the bridge knows of one drive (written by the receive thread)."""

    side: str
    node: Any
    direction: int
    statusword: int | None = None
    position: int = 0
    velocity: int = 0
    reports: int = 0
    """TPDO1 frames received (statusword + position)."""
    velocity_reports: int = 0
    """TPDO2 frames received (velocity actual)."""
    velocity_at: float = -math.inf
    heartbeat_at: float = -math.inf
    nmt: int | None = None
    """NMT state of the last heartbeat (``None``: none since the start)."""
    operational_seen: bool = False
    last_emcy: str = ""
    controlword: int = 0
    label: str = field(default="")

    @property
    def state(self) -> str:
        return (
            "no statusword yet" if self.statusword is None else ds402.drive_state(self.statusword)
        )


def encode_rpdo1(controlword: int, target_velocity: int) -> bytes:
    """RPDO1 as the profile maps it: controlword (u16) then target velocity (i32), LE."""
    return struct.pack("<Hi", controlword, target_velocity)


class Cia402Profile(Profile):
    """Two CiA 402 drives (see the module docstring)."""

    name = "cia402"
    options = Cia402Options
    default_rate = 20.0
    min_rate = 5.0
    supervise_period = 0.05

    def __init__(self, options: Any, link: Any, *, odom_timeout: float) -> None:
        super().__init__(options, link, odom_timeout=odom_timeout)
        o: Cia402Options = options
        self.network = canopen.Network(_LinkBus(link))  # type: ignore[arg-type]
        self.drives = [
            self._add(side, node_id, direction)
            for side, node_id, direction in (
                ("left", o.left_node, o.left_direction),
                ("right", o.right_node, o.right_direction),
            )
        ]
        per_count = 1.0 / o.units_per_metre
        self._odometry = WheelOdometry(
            Counter(metres_per_count=o.left_direction * per_count),
            Counter(metres_per_count=o.right_direction * per_count),
            track_width=o.track_width,
        )
        self._used = [0, 0]
        self._changed = threading.Condition()
        self._running = False
        self._started = math.inf

    def _add(self, side: str, node_id: int, direction: int) -> _Drive:
        node = self.network.add_node(node_id, ds402.object_dictionary(node_id))
        node.sdo.RESPONSE_TIMEOUT = self.opts.sdo_timeout
        drive = _Drive(
            side=side, node=node, direction=direction, label=f"drive {side} (node {node_id})"
        )
        node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, drive))
        node.emcy.add_callback(functools.partial(self._on_emcy, drive))
        return drive

    @property
    def source(self) -> str:
        return "TPDO1/TPDO2 of both drives"

    # -- start and stop --------------------------------------------------------------------------

    def start(self) -> None:
        for drive in self.drives:
            try:
                self._configure(drive)
            except SdoCommunicationError as exc:
                raise BridgeTimeoutError(
                    f"{drive.label} does not answer SDO requests ({exc}): is it powered, on this "
                    "bus, with this node id and bitrate?"
                ) from exc
            except SdoAbortedError as exc:
                raise BridgeError(f"{drive.label} refused its configuration: {exc}") from exc
        for drive in self.drives:
            drive.node.nmt.state = "OPERATIONAL"
        self.network.sync.start(1.0 / self.opts.sync_rate)
        self._enable()
        # Heartbeats sent before a drive took the NMT start have all arrived by now (its TPDOs,
        # sent once started, came after them): judge its NMT state from the next ones, due
        # within the timeout (supervise counts a heartbeat's age from the start at the most).
        self._started = time.monotonic()
        for drive in self.drives:
            drive.nmt, drive.operational_seen = None, False
        self._running = True

    def _configure(self, drive: _Drive) -> None:
        o: Cia402Options = self.opts
        node, nid = drive.node, drive.node.id
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[ds402.HEARTBEAT_TIME].raw = round(o.heartbeat_period * 1000)
        node.sdo[ds402.MODES_OF_OPERATION].raw = ds402.PROFILE_VELOCITY
        layouts = (
            (node.rpdo[1], 0x200 + nid, 255, (ds402.CONTROLWORD, ds402.TARGET_VELOCITY)),
            (node.tpdo[1], 0x180 + nid, 1, (ds402.STATUSWORD, ds402.POSITION_ACTUAL)),
            (node.tpdo[2], 0x280 + nid, 1, (ds402.VELOCITY_ACTUAL,)),
        )
        for pdo, cob_id, trans_type, objects in layouts:
            pdo.clear()
            for index in objects:
                pdo.add_variable(index)
            pdo.cob_id, pdo.trans_type, pdo.enabled = cob_id, trans_type, True
            pdo.save()
        node.tpdo[1].add_callback(functools.partial(self._on_status, drive))
        node.tpdo[2].add_callback(functools.partial(self._on_velocity, drive))
        if o.drive_timeout:
            try:
                node.sdo[0x1400][5].raw = round(o.drive_timeout * 1000)
            except SdoAbortedError as exc:
                log.warning(
                    "can: %s has no RPDO deadline (%s): keep its own command timeout on",
                    drive.label,
                    exc,
                )
        if o.quick_stop_option_code != "keep":
            try:
                node.sdo[ds402.QUICK_STOP_OPTION_CODE].raw = o.quick_stop_option_code
            except SdoAbortedError as exc:
                log.warning(
                    "can: %s refused quick stop option code %d (0x605A) (%s): its own "
                    "quick-stop reaction stays; check that it ends in SWITCH ON DISABLED",
                    drive.label,
                    o.quick_stop_option_code,
                    exc,
                )

    def _enable(self) -> None:
        deadline = time.monotonic() + self.opts.enable_timeout
        with self._changed:
            while not all(d.state == ds402.OPERATION_ENABLED for d in self.drives):
                if time.monotonic() > deadline:
                    states = "; ".join(
                        f"{d.label}: {d.state}"
                        + (
                            f" (statusword 0x{d.statusword:04X})"
                            if d.statusword is not None
                            else ""
                        )
                        + (f", last EMCY {d.last_emcy}" if d.last_emcy else "")
                        for d in self.drives
                    )
                    raise BridgeError(
                        f"the drives did not reach OPERATION ENABLED within "
                        f"{self.opts.enable_timeout} s (enable_timeout): {states}"
                    )
                for drive in self.drives:
                    if drive.statusword is not None:
                        step = ds402.enable_step(drive.state, drive.controlword)
                        if step is not None:
                            self._send_rpdo(drive, step, 0)
                self._changed.wait(2.0 / self.opts.sync_rate)

    def stop(self) -> None:
        """The disable sequence (the module docstring's "Close"); after a failed start too.
        Every step is tried whatever the ones before did: a failure is logged, not raised."""
        self._running = False
        enabled = [d.state == ds402.OPERATION_ENABLED for d in self.drives]
        for drive, on in zip(self.drives, enabled, strict=True):
            controlword = ds402.CW_ENABLE_OPERATION if on else ds402.CW_QUICK_STOP
            self._attempt(f"zero velocity to {drive.label}", self._send_rpdo, drive, controlword)
        powered = [d for d, on in zip(self.drives, enabled, strict=True) if on]
        turning = self._await_standstill(powered)
        for drive, on in zip(self.drives, enabled, strict=True):
            if not on:
                continue
            if drive.side in turning:
                log.warning(
                    "can: %s %s after stop_timeout=%s s: quick stop (0x02) instead of shutdown, "
                    "so that the base brakes instead of coasting",
                    drive.label,
                    turning[drive.side],
                    self.opts.stop_timeout,
                )
            controlword = (
                ds402.CW_SHUTDOWN
                if drive.side not in turning and drive.state == ds402.OPERATION_ENABLED
                else ds402.CW_QUICK_STOP
            )
            what = "shutdown" if controlword == ds402.CW_SHUTDOWN else "quick stop"
            self._attempt(f"{what} to {drive.label}", self._send_rpdo, drive, controlword)
        self._attempt("stopping SYNC", self.network.sync.stop)
        for drive in self.drives:
            self._attempt(
                f"NMT pre-operational to {drive.label}",
                setattr,
                drive.node.nmt,
                "state",
                "PRE-OPERATIONAL",
            )

    def _await_standstill(self, drives: list[_Drive]) -> dict[str, str]:
        """Wait up to ``stop_timeout`` for a velocity actual of each of ``drives``, received
        from now on, below :data:`STANDSTILL`. Returns, by side, why each drive that did not
        get there is not known to stand still (empty: all stand still)."""
        limit = STANDSTILL * self.opts.velocity_units_per_metre
        marks = {d.side: d.velocity_reports for d in drives}
        deadline = time.monotonic() + self.opts.stop_timeout

        def turning() -> dict[str, str]:
            wrong = {}
            for d in drives:
                if d.velocity_reports <= marks[d.side]:
                    wrong[d.side] = "sent no velocity actual (TPDO2) since the zero command"
                elif abs(d.velocity) > limit:
                    speed = abs(d.velocity) / self.opts.velocity_units_per_metre
                    wrong[d.side] = f"still turns its wheel at {speed:.3f} m/s"
            return wrong

        with self._changed:
            while (wrong := turning()) and (remaining := deadline - time.monotonic()) > 0:
                self._changed.wait(remaining)
        return wrong

    @staticmethod
    def _attempt(what: str, action: Callable[..., object], *args: Any) -> None:
        """``action(*args)``, one step of the disable sequence: a failure is logged."""
        try:
            action(*args)
        except Exception as exc:
            log.warning("can: disable sequence: %s failed (%s); going on", what, exc)

    # -- commands --------------------------------------------------------------------------------

    def _send_rpdo(self, drive: _Drive, controlword: int, velocity: int = 0) -> None:
        drive.controlword = controlword
        self.link.send(self._rpdo(drive, controlword, velocity))

    def _rpdo(self, drive: _Drive, controlword: int, velocity: int) -> can.Message:
        return can.Message(
            arbitration_id=0x200 + drive.node.id,
            data=encode_rpdo1(controlword, velocity),
            is_extended_id=False,
        )

    def command(self, linear: float, angular: float) -> list[can.Message]:
        """Enable operation with the wheel's target velocity to a drive last reported in
        OPERATION ENABLED; quick stop with velocity 0 to any other (never re-enable one)."""
        speeds = wheel_speeds(linear, angular, self.opts.track_width)
        scale = self.opts.velocity_units_per_metre
        frames = []
        for drive, speed in zip(self.drives, speeds, strict=True):
            controlword, target = ds402.CW_QUICK_STOP, 0
            if drive.state == ds402.OPERATION_ENABLED:
                controlword = ds402.CW_ENABLE_OPERATION
                target = round(speed * scale * drive.direction)
            drive.controlword = controlword
            frames.append(self._rpdo(drive, controlword, target))
        return frames

    # -- what the drives report (receive thread) -------------------------------------------------

    def on_frame(self, msg: can.Message) -> None:
        self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _on_status(self, drive: _Drive, pdo: PdoMap) -> None:
        if len(pdo.data) != 6:
            raise MalformedFrame(f"TPDO1 of {drive.label}: {len(pdo.data)} bytes, expected 6")
        statusword, position = struct.unpack("<Hi", bytes(pdo.data))
        with self._changed:
            drive.statusword, drive.position = statusword, position
            drive.reports += 1
            self._changed.notify_all()
        if self._running:
            self._check_state(drive)
            self._integrate(float(pdo.timestamp or time.time()))

    def _on_velocity(self, drive: _Drive, pdo: PdoMap) -> None:
        if len(pdo.data) != 4:
            raise MalformedFrame(f"TPDO2 of {drive.label}: {len(pdo.data)} bytes, expected 4")
        (velocity,) = struct.unpack("<i", bytes(pdo.data))
        with self._changed:
            drive.velocity, drive.velocity_at = velocity, time.monotonic()
            drive.velocity_reports += 1
            self._changed.notify_all()

    def _check_state(self, drive: _Drive) -> None:
        state = drive.state
        if state == ds402.OPERATION_ENABLED:
            return
        emcy = f", last EMCY {drive.last_emcy}" if drive.last_emcy else ""
        what = (
            "is in FAULT"
            if state in (ds402.FAULT, ds402.FAULT_REACTION)
            else f"left OPERATION ENABLED (now {state})"
        )
        self.link.fault(f"{drive.label} {what} (statusword 0x{drive.statusword:04X}{emcy})")

    def _integrate(self, stamp: float) -> None:
        left, right = self.drives
        if left.reports <= self._used[0] or right.reports <= self._used[1]:
            return  # wait for the other drive's report of this SYNC
        self._used = [left.reports, right.reports]
        pose = self._odometry.update(left.position, right.position)
        scale = self.opts.velocity_units_per_metre
        linear, angular = body_twist(
            left.velocity * left.direction / scale,
            right.velocity * right.direction / scale,
            self.opts.track_width,
        )
        self.link.odometry(
            Odometry(x=pose.x, y=pose.y, yaw=pose.yaw, linear=linear, angular=angular, stamp=stamp)
        )

    def _on_heartbeat(self, drive: _Drive, state: int) -> None:
        drive.heartbeat_at, drive.nmt = time.monotonic(), state
        drive.operational_seen = drive.operational_seen or state == NMT_OPERATIONAL

    def _on_emcy(self, drive: _Drive, err: EmcyError) -> None:
        if err.code == 0:
            return  # error reset / no error
        desc = err.get_desc() or "no description"
        drive.last_emcy = f"0x{err.code:04X} ({desc}), register 0x{err.register:02X}"
        log.warning("can: %s: emergency %s", drive.label, drive.last_emcy)

    def supervise(self, now: float) -> None:
        if not self._running:
            return
        for drive in self.drives:
            if now - max(drive.heartbeat_at, self._started) > self.opts.heartbeat_timeout:
                seen = (
                    "no heartbeat"
                    if drive.heartbeat_at == -math.inf
                    else f"no heartbeat for {now - drive.heartbeat_at:.2f} s"
                )
                self.link.fault(
                    f"{drive.label}: {seen} (heartbeat_timeout {self.opts.heartbeat_timeout} s): "
                    "is it powered and on the bus?"
                )
            elif drive.nmt not in (None, NMT_OPERATIONAL) and (
                drive.operational_seen or now - self._started > self.opts.heartbeat_timeout
            ):
                now_in = NMT_NAMES.get(drive.nmt, str(drive.nmt))
                self.link.fault(
                    f"{drive.label} left NMT operational (now {now_in}): did it restart?"
                )

    def stale(self, now: float) -> str | None:
        for drive in self.drives:
            age = now - drive.velocity_at
            if age <= self.odom_timeout:
                continue
            if drive.velocity_at == -math.inf:
                return (
                    f"no velocity actual (TPDO2, 0x{0x280 + drive.node.id:X}) from {drive.label} "
                    "yet: does it send TPDO2 on SYNC?"
                )
            return (
                f"no velocity actual (TPDO2) from {drive.label} for {age:.2f} s "
                f"(odom_timeout {self.odom_timeout} s)"
            )
        return None


class _LinkBus:
    """What canopen needs of a bus, on the bridge's link (sends go where the bridge's go;
    receiving is the bridge's: it feeds :meth:`canopen.Network.notify`)."""

    def __init__(self, link: Any) -> None:
        self._link = link
        self._tasks: list[Any] = []
        self.channel_info = "the can bridge's bus"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._link.send(msg)

    def send_periodic(self, msg: can.Message, period: float) -> Any:
        task = _Periodic(self, msg, period)
        self._tasks.append(task)
        return task


class _Periodic:
    """A periodic send in a thread of its own (SYNC), through the bridge's link."""

    def __init__(self, bus: _LinkBus, msg: can.Message, period: float) -> None:
        self._bus, self._msg, self._period = bus, msg, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="can-sync", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.wait(max(0.0, next_at - time.monotonic())):
            try:
                self._bus.send(self._msg)
            except can.CanError as exc:
                log.warning("can: SYNC not sent: %s", exc)
            next_at += self._period

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def modify_data(self, msg: can.Message) -> None:
        self._msg = msg
