"""A stand-in AgileX base (UGV protocol v2) on any python-can bus: an ideal differential-drive
base in a walled square that behaves as a Scout does where it matters to the bridge.

    python -m bridges.real_robot.sim_agilex --interface udp_multicast --channel 239.74.163.3

* It starts in standby: motion commands (0x111) are ignored until CAN command mode is selected
  (0x421, byte 0 = 0x01), and again whenever it is back in standby.
* It stops ``--cmd-timeout`` seconds (0.5) after the last motion command (0: never, like a base
  whose own timeout is switched off: the safety tests use that to prove the bridge).
* Every tick (``--rate`` Hz) it sends system state (0x211), motion state (0x221), the wheel
  odometers (0x311, millimetres, from ``--track-width``) and the safety bumper (0x331, 1 while
  touching a wall or an obstacle).

An operator (a test) can press and release the e-stop, raise an exception (latched, as on the
real base), take over with the remote control and hand it back, or drop it to standby.
Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

import sys
from typing import Any

import can

from bridges.real_robot import agilex as ax
from bridges.real_robot.profile import MalformedFrame
from bridges.real_robot.sim_core import TickingBase, base_options
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser


class SimAgilexBase(TickingBase):
    """The base on ``bus``; :meth:`start` runs it in a thread, :meth:`stop` ends it."""

    def __init__(
        self, bus: Any, *, track_width: float = 0.4, battery: float = 25.2, **physics: Any
    ) -> None:
        super().__init__(bus, name="sim-agilex-base", **physics)
        self.track_width = track_width
        self.battery = battery
        self.mode = ax.MODE_STANDBY
        self.vehicle_state = ax.VEHICLE_NORMAL
        self.error_code = 0
        self.odometers = [0.0, 0.0]
        """Millimetres each wheel (left, right) has travelled."""
        self.mode_requests = 0
        """0x421 frames received."""
        self.ignored = 0
        """Motion commands ignored (not in CAN mode, e-stop, exception)."""
        self._count = 0

    # -- what an operator does -------------------------------------------------------------------

    def press_estop(self) -> None:
        self.vehicle_state = ax.VEHICLE_ESTOP

    def release_estop(self) -> None:
        if self.vehicle_state == ax.VEHICLE_ESTOP:
            self.vehicle_state = ax.VEHICLE_NORMAL

    def fail(self, error_code: int) -> None:
        """Enter the exception state (kept until the base is 'power-cycled': a new stand-in)."""
        self.vehicle_state, self.error_code = ax.VEHICLE_EXCEPTION, error_code

    def take_remote(self) -> None:
        self.mode = ax.MODE_RC

    def release_remote(self) -> None:
        self.mode = ax.MODE_STANDBY

    def leave_can_mode(self) -> None:
        if self.mode == ax.MODE_CAN:
            self.mode = ax.MODE_STANDBY

    # -- the base --------------------------------------------------------------------------------

    def _handle(self, msg: Any) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            if msg.arbitration_id == ax.CONTROL_MODE_CONFIG:
                self.mode_requests += 1
                if msg.data[:1] == bytes([ax.MODE_CAN]) and self.mode != ax.MODE_RC:
                    self.mode = ax.MODE_CAN
            elif msg.arbitration_id == ax.MOTION_COMMAND:
                linear, angular = ax.decode_motion_state(msg.data)  # same layout as 0x111
                if self.mode == ax.MODE_CAN and self.vehicle_state == ax.VEHICLE_NORMAL:
                    self.command(linear, angular)
                else:
                    self.ignored += 1
        except (MalformedFrame, IndexError):
            return

    def _twist(self, now: float) -> tuple[float, float]:
        if self.mode != ax.MODE_CAN or self.vehicle_state != ax.VEHICLE_NORMAL:
            return 0.0, 0.0
        return super()._twist(now)

    def _publish(self, dt: float) -> None:
        st = self.state
        half = st.angular * self.track_width / 2.0
        self.odometers[0] += (st.linear - half) * dt * 1000.0
        self.odometers[1] += (st.linear + half) * dt * 1000.0
        self._count = (self._count + 1) % 256
        system = ax.SystemState(
            vehicle_state=self.vehicle_state,
            control_mode=self.mode,
            battery_voltage=self.battery,
            error_code=self.error_code,
            count=self._count,
        )
        for fid, data in (
            (ax.SYSTEM_STATE, ax.encode_system_state(system)),
            (ax.MOTION_STATE, ax.encode_motion_state(st.linear, st.angular)),
            (ax.ODOMETRY, ax.encode_odometry(*(round(v) for v in self.odometers))),
            (ax.BUMPER, bytes([int(st.touching), 0, 0, 0, 0, 0, 0, 0])),
        ):
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))


def main(argv: list[str] | None = None) -> int:
    p = standin_parser("python -m bridges.real_robot.sim_agilex", __doc__.splitlines()[0])
    p.add_argument("--interface", default="udp_multicast", help="python-can interface")
    p.add_argument("--channel", default="239.74.163.3", help="the interface's channel")
    p.add_argument("--track-width", type=float, default=0.4, help="wheel track, m")
    args = p.parse_args(argv)
    check_standin_args(p, args)
    if args.track_width <= 0:
        p.error("--track-width must be > 0")
    bus = can.Bus(interface=args.interface, channel=args.channel)
    base = SimAgilexBase(bus, track_width=args.track_width, **base_options(args)).start()

    def stop() -> None:
        base.stop()
        bus.shutdown()

    banner = f"sim_agilex: {args.interface} {args.channel} at {args.rate:g} Hz"
    return serve_until_signalled(banner, stop)


if __name__ == "__main__":
    sys.exit(main())
