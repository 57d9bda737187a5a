"""A stand-in CiA 402 base on any python-can bus: two motor drives (canopen ``LocalNode``s with
the CiA 402 state machine) turning the wheels of an ideal differential-drive base in a walled
square.

    python -m bridges.real_robot.sim_cia402 --interface udp_multicast --channel 239.74.163.4

Each drive answers SDO requests on its object dictionary (``bridges.real_robot.ds402``), follows
NMT commands, sends its heartbeat at the period written to 0x1017, takes its PDO layout from
what the master wrote to 0x1400/0x1600/0x1800/0x1A00 when it is started (NMT operational),
follows the controlword through the CiA 402 states, drives its wheel at the target velocity
only in OPERATION ENABLED and profile velocity mode, and sends its synchronous TPDOs on every
SYNC. A drive stops its wheel ``--cmd-timeout`` seconds (0.5) after the last RPDO (0: never,
so that the safety tests prove the bridge).

The motor follows what the drive asks of it on ramps, in velocity units per second: profile
acceleration / deceleration (0x6083 / 0x6084) in OPERATION ENABLED, the quick stop option code's
ramp (0x605A, 0x6085; see :mod:`~bridges.real_robot.ds402`) in QUICK STOP ACTIVE, which ends in
SWITCH ON DISABLED once the motor stands for codes 0-4. A ramp of 0 is instantaneous (the ideal
base, the default). Wherever else the drive function is off (shutdown and disable voltage
switch the power stage off at once: shutdown option code 0, the common one), the motor rolls
out at ``coast`` (0: stops at once); :attr:`SimDrive.released` records the motor's speed at each
such moment, so a test sees a base left to coast. A test can put a drive in FAULT (with an
EMCY), silence it (no heartbeat, no PDOs: a drive that lost power), assert its quick-stop input
(:attr:`SimDrive.quick_stop_input`, as a hardware emergency stop wired to it does), make it
refuse quick stop option codes or send no heartbeat. Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

import math
import struct
import sys
import time
from typing import Any

import can
import canopen
from canopen.pdo import PdoMap
from canopen.sdo.exceptions import SdoAbortedError

from bridges.real_robot import ds402
from bridges.real_robot.odometry import body_twist
from bridges.real_robot.sim_core import TickingBase, base_options
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser

_DRIVING = (ds402.OPERATION_ENABLED, ds402.QUICK_STOP_ACTIVE)
"""States in which the drive function is on (the motor is driven, or braked under power)."""
_RAMPS = {
    ds402.PROFILE_ACCELERATION: "acceleration",
    ds402.PROFILE_DECELERATION: "deceleration",
    ds402.QUICK_STOP_DECELERATION: "quick_stop_deceleration",
}
"""The ramp objects and the :class:`SimDrive` attributes that hold them."""


def _approach(value: float, goal: float, step: float) -> float:
    """``value`` moved towards ``goal`` by at most ``step`` (``math.inf``: all the way)."""
    if abs(goal - value) <= step:
        return goal
    return value + math.copysign(step, goal - value)


class SimDrive:
    """One CiA 402 drive on ``network`` (velocities in counts/s, positions in counts); its
    state is changed on the base's thread only, but for :meth:`fail`."""

    def __init__(
        self,
        network: Any,
        node_id: int,
        *,
        cmd_timeout: float,
        deceleration: int = 0,
        quick_stop_deceleration: int = 0,
        coast: float = 0.0,
    ) -> None:
        self.node = network.create_node(node_id, ds402.object_dictionary(node_id))
        self.state = ds402.SWITCH_ON_DISABLED  # NOT READY passes by itself after boot
        self.controlword = 0
        self.mode = 0
        self.target = 0
        self.target_at = -math.inf
        self.position = 0.0
        self.velocity = 0.0
        """Velocity actual value (0x606C): the wheel's speed as the base moved it."""
        self.speed = 0.0
        """Counts/s the drive turns its motor at (what the base's physics gets)."""
        self.acceleration = 0
        """Profile acceleration (0x6083), counts/s per second; 0: at once."""
        self.deceleration = deceleration
        """Profile deceleration (0x6084), counts/s per second; 0: at once."""
        self.quick_stop_deceleration = quick_stop_deceleration
        """Quick stop deceleration (0x6085), counts/s per second; 0: at once."""
        self.coast = coast
        """Counts/s per second an unpowered motor loses (friction); 0: it stops at once."""
        self.quick_stop_option = ds402.QS_DEFAULT
        """Quick stop option code (0x605A)."""
        self.quick_stop_options = tuple(range(9))
        """The codes the drive accepts in 0x605A (others: SDO abort 0x06090030)."""
        self.quick_stop_input = False
        """The drive's quick-stop input is asserted (a hardware emergency stop wired to it):
        the drive treats every controlword as having the quick stop bit (2) cleared."""
        self.heartbeats = True
        """False: the drive takes 0x1017 but never sends a heartbeat."""
        self.released: list[float] = []
        """The motor's speed (counts/s) each time the drive function went off (shutdown,
        disable voltage, a fault, the end of a quick stop): not 0 means it was left to coast."""
        self.error_code = 0
        self.silent = False
        self.cmd_timeout = cmd_timeout
        self.rpdos = 0
        self._was_operational = False
        self._advanced_at: float | None = None
        start_heartbeat = self.node.nmt.start_heartbeat

        def heartbeat_if_on(period_ms: int) -> None:
            start_heartbeat(period_ms if self.heartbeats else 0)

        # NmtSlave starts its heartbeat on a write of 0x1017 through this attribute
        setattr(self.node.nmt, "start_heartbeat", heartbeat_if_on)  # noqa: B010
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        for pdo in self.node.rpdo.map.values():
            pdo.add_callback(self._on_rpdo)
        network.subscribe(0, self._on_nmt)

    @property
    def operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL" and not self.silent

    def fail(self, code: int = 0x2310) -> None:
        """Enter FAULT (0x2310: continuous over-current) and send the EMCY."""
        self._enter(ds402.FAULT)
        self.error_code = code
        self.node.emcy.send(code, register=0x01)

    def silence(self) -> None:
        """Stop answering: no heartbeat, no PDOs (a drive that lost power)."""
        self.silent = True
        self.node.nmt.stop_heartbeat()

    def _enter(self, state: str) -> None:
        if self.state in _DRIVING and state not in _DRIVING:
            self.released.append(self.speed)
        self.state = state

    def advance(self, now: float) -> float:
        """Counts/s the drive turns its motor at now: the ramp since the last call towards what
        the state asks, then the transitions the drive takes by itself (the quick-stop input,
        the end of a quick stop)."""
        dt = 0.0 if self._advanced_at is None else now - self._advanced_at
        self._advanced_at = now
        if self.quick_stop_input and self.state == ds402.OPERATION_ENABLED:
            self._enter(ds402.QUICK_STOP_ACTIVE)  # transition 11
        elif self.quick_stop_input and self.state in (ds402.READY, ds402.SWITCHED_ON):
            self._enter(ds402.SWITCH_ON_DISABLED)  # transitions 7, 10
        code = self.quick_stop_option
        if self.state == ds402.QUICK_STOP_ACTIVE and code == 0:
            self._enter(ds402.SWITCH_ON_DISABLED)  # drive function off at once: it coasts
        demand, rate = self._demand(now)
        self.speed = _approach(self.speed, demand, rate * dt if rate > 0 else math.inf)
        if self.state == ds402.QUICK_STOP_ACTIVE and 1 <= code <= 4 and self.speed == 0:
            self._enter(ds402.SWITCH_ON_DISABLED)  # transition 12
        return self.speed

    def _demand(self, now: float) -> tuple[float, float]:
        """The speed the drive drives its motor towards and the ramp (counts/s per second)."""
        if self.silent or self.state not in _DRIVING:
            return 0.0, self.coast
        if self.state == ds402.QUICK_STOP_ACTIVE:
            # 1, 5: the slow-down ramp; 2, 6: the quick-stop ramp; 3, 4, 7, 8 (current and
            # voltage limits) are modelled by the quick-stop ramp too
            slow = self.quick_stop_option in (1, 5)
            return 0.0, self.deceleration if slow else self.quick_stop_deceleration
        fresh = self.cmd_timeout <= 0 or now - self.target_at <= self.cmd_timeout
        if self.operational and self.mode == ds402.PROFILE_VELOCITY and fresh:
            demand = float(self.target)
        else:
            demand = 0.0
        faster = abs(demand) > abs(self.speed) and demand * self.speed >= 0
        return demand, self.acceleration if faster else self.deceleration

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        operational = self.node.nmt.state == "OPERATIONAL"
        if operational and not self._was_operational:
            self.node.rpdo.read()  # the layout the master wrote, from the data store
            self.node.tpdo.read()
        self._was_operational = operational

    def _on_rpdo(self, pdo: PdoMap) -> None:
        if not self.operational:
            return
        self.rpdos += 1
        for var in pdo.map:
            self.node.set_data(var.index, var.subindex, var.get_data())

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if index == ds402.CONTROLWORD:
            (cw,) = struct.unpack("<H", data)
            applied = cw & ~0x04 if self.quick_stop_input else cw
            self._enter(
                ds402.apply_controlword(
                    self.state,
                    applied,
                    self.controlword,
                    quick_stop_option_code=self.quick_stop_option,
                )
            )
            self.controlword = cw
        elif index == ds402.TARGET_VELOCITY:
            (self.target,) = struct.unpack("<i", data)
            self.target_at = time.monotonic()
        elif index == ds402.MODES_OF_OPERATION:
            (self.mode,) = struct.unpack("<b", data)
        elif index == ds402.QUICK_STOP_OPTION_CODE:
            (code,) = struct.unpack("<h", data)
            if code not in self.quick_stop_options:
                raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
            self.quick_stop_option = code
        elif index in _RAMPS:
            (value,) = struct.unpack("<I", data)
            setattr(self, _RAMPS[index], value)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        values = {
            ds402.STATUSWORD: ds402.statusword_of(self.state),
            ds402.POSITION_ACTUAL: (round(self.position) + 2**31) % 2**32 - 2**31,
            ds402.VELOCITY_ACTUAL: round(self.velocity),
            ds402.MODES_DISPLAY: self.mode,
            ds402.ERROR_CODE: self.error_code,
            ds402.QUICK_STOP_OPTION_CODE: self.quick_stop_option,
            **{i: int(getattr(self, name)) for i, name in _RAMPS.items()},
        }
        return values.get(index)

    def on_sync(self) -> None:
        if not self.operational:
            return
        for pdo in self.node.tpdo.map.values():
            if pdo.enabled and pdo.trans_type is not None and 1 <= pdo.trans_type <= 240:
                for var in pdo.map:
                    var.set_data(self.node.get_data(var.index, var.subindex))
                pdo.transmit()


class SimCia402Base(TickingBase):
    """Two drives (``node_ids``: left, right) turning the wheels of the base on ``bus``;
    ``deceleration`` (0x6084), ``quick_stop_deceleration`` (0x6085) and ``coast`` are the
    drives' ramps (counts/s per second, 0: at once)."""

    def __init__(
        self,
        bus: Any,
        *,
        node_ids: tuple[int, int] = (1, 2),
        wheel_radius: float = 0.1,
        track_width: float = 0.4,
        gear_ratio: float = 10.0,
        encoder_resolution: int = 4096,
        directions: tuple[int, int] = (1, -1),
        deceleration: int = 0,
        quick_stop_deceleration: int = 0,
        coast: float = 0.0,
        **physics: Any,
    ) -> None:
        super().__init__(bus, name="sim-cia402-base", **physics)
        self.network = canopen.Network(bus)
        self.drives = [
            SimDrive(
                self.network,
                nid,
                cmd_timeout=self.cmd_timeout,
                deceleration=deceleration,
                quick_stop_deceleration=quick_stop_deceleration,
                coast=coast,
            )
            for nid in node_ids
        ]
        self.network.subscribe(0x80, lambda *_: self._on_sync())
        self.track_width = track_width
        self.directions = directions
        self.counts_per_metre = encoder_resolution * gear_ratio / (2 * math.pi * wheel_radius)

    def _handle(self, msg: Any) -> None:
        if not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def _on_sync(self) -> None:
        for drive in self.drives:
            drive.on_sync()

    def _twist(self, now: float) -> tuple[float, float]:
        left, right = (
            d.advance(now) * sign / self.counts_per_metre
            for d, sign in zip(self.drives, self.directions, strict=True)
        )
        return body_twist(left, right, self.track_width)

    def _publish(self, dt: float) -> None:
        st = self.state
        half = st.angular * self.track_width / 2.0
        for drive, sign, speed in zip(
            self.drives, self.directions, (st.linear - half, st.linear + half), strict=True
        ):
            drive.velocity = speed * sign * self.counts_per_metre
            drive.position += drive.velocity * dt


def main(argv: list[str] | None = None) -> int:
    p = standin_parser("python -m bridges.real_robot.sim_cia402", __doc__.splitlines()[0])
    p.add_argument("--interface", default="udp_multicast", help="python-can interface")
    p.add_argument("--channel", default="239.74.163.4", help="the interface's channel")
    p.add_argument("--nodes", default="1,2", help="node ids of the left and right drives")
    p.add_argument("--wheel-radius", type=float, default=0.1, help="m")
    p.add_argument("--track-width", type=float, default=0.4, help="m")
    p.add_argument("--gear-ratio", type=float, default=10.0, help="motor turns per wheel turn")
    p.add_argument("--encoder-resolution", type=int, default=4096, help="counts per motor turn")
    args = p.parse_args(argv)
    check_standin_args(p, args)
    try:
        left, right = (int(n) for n in args.nodes.split(","))
    except ValueError:
        p.error(f"--nodes: expected LEFT,RIGHT node ids, got {args.nodes!r}")
    bus = can.Bus(interface=args.interface, channel=args.channel)
    base = SimCia402Base(
        bus,
        node_ids=(left, right),
        wheel_radius=args.wheel_radius,
        track_width=args.track_width,
        gear_ratio=args.gear_ratio,
        encoder_resolution=args.encoder_resolution,
        **base_options(args),
    ).start()

    def stop() -> None:
        base.stop()
        bus.shutdown()

    banner = f"sim_cia402: drives {left},{right} on {args.interface} {args.channel}"
    return serve_until_signalled(banner, stop)


if __name__ == "__main__":
    sys.exit(main())
