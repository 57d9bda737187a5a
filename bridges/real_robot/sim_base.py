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

import math
import sys
import threading
import time
from typing import Any

import can

from bridges.kinematics import BaseState, advance
from bridges.layouts import make_layout
from bridges.real_robot.bridge import decode, default_dbc, load_frames
from bridges.standin import check_standin_args, serve_until_signalled, standin_parser


class SimCanBase:
    """The base on ``bus``; :meth:`start` runs it in a thread, :meth:`stop` ends it."""

    def __init__(
        self,
        bus: Any,
        *,
        rate: float = 50.0,
        arena_size: float = 4.0,
        layout: str = "empty",
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        radius: float = 0.2,
        cmd_timeout: float = 0.5,
        dbc: str = "",
    ) -> None:
        self._command, self._pose, self._motion = load_frames(
            dbc or default_dbc(), "Command", "Pose", "Motion"
        )
        self.bus, self.rate, self.radius = bus, rate, radius
        self.arena = make_layout(layout, size=arena_size)
        self.cmd_timeout = cmd_timeout
        self.state = BaseState(*start)
        self.commands = 0
        self._cmd = (0.0, 0.0)
        self._cmd_time = -math.inf
        self._counter = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="sim-can-base", daemon=True)

    def start(self) -> SimCanBase:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def place(self, x: float, y: float, yaw: float = 0.0) -> None:
        """Put the base at rest at a pose, as an operator carrying the robot would."""
        with self._lock:
            self.state = BaseState(x, y, yaw)

    def _run(self) -> None:
        tick = 1.0 / self.rate
        last = next_tick = time.monotonic()
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=max(0.0, next_tick - time.monotonic()))
            if msg is not None and msg.arbitration_id == self._command.frame_id:
                cmd = decode(self._command, msg.data)
                self._cmd = (cmd["linear"], cmd["angular"])
                self._cmd_time = time.monotonic()
                self.commands += 1
            now = time.monotonic()
            if now < next_tick:
                continue
            next_tick += tick
            fresh = self.cmd_timeout <= 0 or now - self._cmd_time <= self.cmd_timeout
            linear, angular = self._cmd if fresh else (0.0, 0.0)
            with self._lock:
                self.state = advance(
                    self.state, linear, angular, now - last, self.arena, self.radius
                )
            last = now
            self._send()

    def _send(self) -> None:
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
    base = SimCanBase(
        bus,
        rate=args.rate,
        arena_size=args.arena_size,
        radius=args.radius,
        cmd_timeout=args.cmd_timeout,
        dbc=args.dbc,
        layout=args.layout,
        start=args.start,
    ).start()

    def stop() -> None:
        base.stop()
        bus.shutdown()

    banner = f"sim_base: {args.interface} {args.channel} at {args.rate:g} Hz"
    return serve_until_signalled(banner, stop)


if __name__ == "__main__":
    sys.exit(main())
