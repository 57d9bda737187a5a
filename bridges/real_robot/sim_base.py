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

import argparse
import math
import signal
import sys
import threading
import time
from typing import Any

import can

from bridges.kinematics import BaseState, advance
from bridges.real_robot.bridge import decode, default_dbc, load_frames


class SimCanBase:
    """The base on ``bus``; :meth:`start` runs it in a thread, :meth:`stop` ends it."""

    def __init__(
        self,
        bus: Any,
        *,
        rate: float = 50.0,
        arena_size: float = 4.0,
        radius: float = 0.2,
        cmd_timeout: float = 0.5,
        dbc: str = "",
    ) -> None:
        self._command, self._pose, self._motion = load_frames(
            dbc or default_dbc(), "Command", "Pose", "Motion"
        )
        self.bus, self.rate, self.half, self.radius = bus, rate, arena_size / 2, radius
        self.cmd_timeout = cmd_timeout
        self.state = BaseState()
        self.commands = 0
        self._cmd = (0.0, 0.0)
        self._cmd_time = -math.inf
        self._counter = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-can-base", daemon=True)

    def start(self) -> SimCanBase:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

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
            fresh = now - self._cmd_time <= self.cmd_timeout
            linear, angular = self._cmd if fresh else (0.0, 0.0)
            self.state = advance(self.state, linear, angular, now - last, self.half, self.radius)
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
    p = argparse.ArgumentParser(
        prog="python -m bridges.real_robot.sim_base", description=__doc__.splitlines()[0]
    )
    p.add_argument("--interface", default="udp_multicast", help="python-can interface")
    p.add_argument("--channel", default="239.74.163.2", help="the interface's channel")
    p.add_argument("--rate", type=float, default=50.0, help="integration and send rate, Hz")
    p.add_argument("--arena-size", type=float, default=4.0, help="side of the walled square, m")
    p.add_argument("--radius", type=float, default=0.2, help="radius of the base, m")
    p.add_argument(
        "--cmd-timeout", type=float, default=0.5, help="stop after this long without a command, s"
    )
    p.add_argument("--dbc", default="", help="DBC file (default: the package's fedrl_base.dbc)")
    args = p.parse_args(argv)
    if args.rate <= 0 or args.arena_size <= 4 * args.radius:
        p.error("--rate must be > 0 and --arena-size > 4 x --radius")
    bus = can.Bus(interface=args.interface, channel=args.channel)
    base = SimCanBase(
        bus,
        rate=args.rate,
        arena_size=args.arena_size,
        radius=args.radius,
        cmd_timeout=args.cmd_timeout,
        dbc=args.dbc,
    ).start()
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(
        f"sim_base: {args.interface} {args.channel} at {args.rate:g} Hz",
        file=sys.stderr,
        flush=True,
    )
    done.wait()
    base.stop()
    bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
