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
so that the safety tests prove the bridge). A test can put a drive in FAULT (with an EMCY) or
silence it (no heartbeat, no PDOs: a drive that lost power). Stops on SIGINT / SIGTERM.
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

from bridges.real_robot import ds402
from bridges.real_robot.odometry import body_twist
from bridges.real_robot.sim_core import TickingBase, base_options
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser


class SimDrive:
    """One CiA 402 drive on ``network`` (velocities in counts/s, positions in counts)."""

    def __init__(self, network: Any, node_id: int, *, cmd_timeout: float) -> None:
        self.node = network.create_node(node_id, ds402.object_dictionary(node_id))
        self.state = ds402.SWITCH_ON_DISABLED  # NOT READY passes by itself after boot
        self.controlword = 0
        self.mode = 0
        self.target = 0
        self.target_at = -math.inf
        self.position = 0.0
        self.velocity = 0.0
        self.error_code = 0
        self.silent = False
        self.cmd_timeout = cmd_timeout
        self.rpdos = 0
        self._was_operational = False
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
        self.state, self.error_code = ds402.FAULT, code
        self.node.emcy.send(code, register=0x01)

    def silence(self) -> None:
        """Stop answering: no heartbeat, no PDOs (a drive that lost power)."""
        self.silent = True
        self.node.nmt.stop_heartbeat()

    def wheel_speed(self, now: float) -> float:
        """Counts/s the drive turns its motor at now."""
        fresh = self.cmd_timeout <= 0 or now - self.target_at <= self.cmd_timeout
        driving = (
            self.operational
            and self.state == ds402.OPERATION_ENABLED
            and self.mode == ds402.PROFILE_VELOCITY
            and fresh
        )
        return float(self.target) if driving else 0.0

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
            self.state = ds402.apply_controlword(self.state, cw, self.controlword)
            self.controlword = cw
        elif index == ds402.TARGET_VELOCITY:
            (self.target,) = struct.unpack("<i", data)
            self.target_at = time.monotonic()
        elif index == ds402.MODES_OF_OPERATION:
            (self.mode,) = struct.unpack("<b", data)

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        values = {
            ds402.STATUSWORD: ds402.statusword_of(self.state),
            ds402.POSITION_ACTUAL: (round(self.position) + 2**31) % 2**32 - 2**31,
            ds402.VELOCITY_ACTUAL: round(self.velocity),
            ds402.MODES_DISPLAY: self.mode,
            ds402.ERROR_CODE: self.error_code,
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
    """Two drives (``node_ids``: left, right) turning the wheels of the base on ``bus``."""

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
        **physics: Any,
    ) -> None:
        super().__init__(bus, name="sim-cia402-base", **physics)
        self.network = canopen.Network(bus)
        self.drives = [
            SimDrive(self.network, nid, cmd_timeout=self.cmd_timeout) for nid in node_ids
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
            d.wheel_speed(now) * sign / self.counts_per_metre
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
