"""A stand-in CAN base: an ideal differential-drive base in a walled square, on any python-can
bus, speaking the frames of ``fedrl_base.dbc``.

    python -m bridges.real_robot.sim_base --interface udp_multicast --channel 239.74.163.2

It reads ``Command`` frames, integrates the unicycle model at ``--rate`` Hz and sends ``Pose``
then ``Motion`` every tick (``contact`` is 1 while the base touches a wall, where it stops). A
command older than ``--cmd-timeout`` seconds stops the base, as real bases do. python-can's
``virtual`` interface only connects buses of one process: use :class:`SimCanBase` in a thread
there, or ``udp_multicast`` across processes (inside a private network namespace on a shared
machine). Stops on SIGINT / SIGTERM.
"""

from __future__ import annotations

import sys
from typing import Any

import can

from bridges.real_robot.dbc import decode, default_dbc, load_frames
from bridges.real_robot.profile import MalformedFrame
from bridges.real_robot.sim_core import TickingBase, base_options
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser


class SimCanBase(TickingBase):
    """The base on ``bus``; :meth:`start` runs it in a thread, :meth:`stop` ends it."""

    def __init__(self, bus: Any, *, dbc: str = "", **physics: Any) -> None:
        super().__init__(bus, name="sim-can-base", **physics)
        self._command, self._pose, self._motion = load_frames(
            dbc or default_dbc(), "Command", "Pose", "Motion"
        )
        self._counter = 0

    def _handle(self, msg: Any) -> None:
        if msg.arbitration_id == self._command.frame_id and not msg.is_error_frame:
            try:
                cmd = decode(self._command, msg.data)
            except MalformedFrame:
                return
            self.command(cmd["linear"], cmd["angular"])

    def _publish(self, dt: float) -> None:
        st = self.state
        self._counter = (self._counter + 1) % 256
        for message, values in (
            (self._pose, {"x": st.x, "y": st.y}),
            (
                self._motion,
                {
                    "yaw": st.yaw,
                    "linear": st.linear,
                    "angular": st.angular,
                    "contact": int(st.touching),
                    "counter": self._counter,
                },
            ),
        ):
            data = message.encode(values)
            self.bus.send(
                can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)
            )


def main(argv: list[str] | None = None) -> int:
    p = standin_parser("python -m bridges.real_robot.sim_base", __doc__.splitlines()[0])
    p.add_argument("--interface", default="udp_multicast", help="python-can interface")
    p.add_argument("--channel", default="239.74.163.2", help="the interface's channel")
    p.add_argument("--dbc", default="", help="DBC file (default: the package's fedrl_base.dbc)")
    args = p.parse_args(argv)
    check_standin_args(p, args)
    bus = can.Bus(interface=args.interface, channel=args.channel)
    base = SimCanBase(bus, dbc=args.dbc, **base_options(args)).start()

    def stop() -> None:
        base.stop()
        bus.shutdown()

    banner = f"sim_base: {args.interface} {args.channel} at {args.rate:g} Hz"
    return serve_until_signalled(banner, stop)


if __name__ == "__main__":
    sys.exit(main())
