"""What the stand-in bases' command lines share (``python -m bridges.ros2.sim_base``,
``python -m bridges.real_robot.sim_base``): the physics options and serving until a signal."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable

from bridges.layouts import LAYOUTS


def parse_pose(text: str) -> tuple[float, float, float]:
    """``X,Y,YAW`` as three floats (an argparse type)."""
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,YAW, got {text!r}") from None
    return x, y, yaw


def standin_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the options every stand-in base has (physics, arena, command timeout)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--rate", type=float, default=50.0, help="integration and publish rate, Hz")
    p.add_argument("--arena-size", type=float, default=4.0, help="side of the walled square, m")
    p.add_argument("--layout", default="empty", choices=LAYOUTS, help="obstacles (bridges.layouts)")
    p.add_argument("--layout-seed", type=int, default=0, help="seed of a random layout")
    p.add_argument("--radius", type=float, default=0.2, help="radius of the base, m")
    p.add_argument(
        "--start", type=parse_pose, default=(0.0, 0.0, 0.0), help="start pose X,Y,YAW (m, m, rad)"
    )
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=0.5,
        help="stop after this long without a command, s (0: never, like a base whose own "
        "command timeout is switched off)",
    )
    return p


def check_standin_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse physics options the stand-in cannot run with."""
    if args.rate <= 0 or args.arena_size <= 4 * args.radius or args.radius <= 0:
        p.error("--rate must be > 0, --radius > 0 and --arena-size > 4 x --radius")


def serve_until_signalled(banner: str, stop: Callable[[], None]) -> int:
    """Print ``banner`` to stderr, wait for SIGINT or SIGTERM, then call ``stop``."""
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(banner, file=sys.stderr, flush=True)
    done.wait()
    stop()
    return 0
