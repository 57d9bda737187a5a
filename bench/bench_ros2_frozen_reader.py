"""A frozen cmd_vel subscriber against a 20 Hz cmd_vel publisher: how often it stalls them.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST python bench/bench_ros2_frozen_reader.py \\
        [--freezes 30] [--mode synchronous|asynchronous|both]

This process publishes ``cmd_vel`` at 20 Hz; a healthy subscriber runs in a process of its
own and notes when each message arrives. A stand-in base (``python -m
bridges.ros2.sim_base``, which subscribes to ``cmd_vel`` too) is started and SIGSTOPped for 2 s,
``--freezes`` times. With Fast DDS's shared-memory transport a reader stopped while it holds a
lock of the transport can block ``publish()`` and hold up delivery to the healthy reader
(``bridges.ros2.bridge.asynchronous_publication``). A freeze counts as a stall when a
``publish()`` took more than 0.2 s, or a message reached the healthy reader more than 0.2 s
after it was published. The publisher's participant is made in rmw_fastrtps's synchronous
mode (its default) or asynchronous mode (what the ``ros2`` bridge uses); the other processes
get neither. Prints per mode the stalls, the longest ``publish()`` and the longest delivery.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import rclpy
import rclpy.context
from geometry_msgs.msg import Twist

from bridges.ros2.bridge import PUBLICATION_MODE_VARIABLE

_HEALTHY = """
import sys, time, rclpy
from geometry_msgs.msg import Twist
rclpy.init()
node = rclpy.create_node("fedrl_healthy_reader", namespace=sys.argv[1])
out = open(sys.argv[2], "a", buffering=1)
node.create_subscription(
    Twist, "cmd_vel", lambda m: out.write(f"{time.monotonic():.6f} {int(m.linear.y)}\\n"), 50
)
rclpy.spin(node)
"""
_STALL = 0.2
_PERIOD = 0.05


def _child_env() -> dict[str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop(PUBLICATION_MODE_VARIABLE, None)  # (only the publisher's mode is under test)
    return env


def run(mode: str, freezes: int, workdir: Path) -> tuple[int, float, float]:
    """(stalls, longest publish() in s, longest delivery to the healthy reader in s)."""
    namespace = f"/fedrl_frozen_{os.getpid()}_{mode}"
    arrivals = workdir / f"healthy_{mode}.log"
    arrivals.touch()
    env = _child_env()
    healthy = subprocess.Popen(
        [sys.executable, "-c", _HEALTHY, namespace, str(arrivals)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    os.environ[PUBLICATION_MODE_VARIABLE] = mode.upper()
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("fedrl_publisher", namespace=namespace, context=context)
    finally:
        del os.environ[PUBLICATION_MODE_VARIABLE]
    pub = node.create_publisher(Twist, "cmd_vel", 10)
    sent: dict[int, float] = {}
    longest_publish = longest_delivery = 0.0
    stalls = 0

    def publish() -> float:
        msg = Twist()
        msg.linear.y = float(len(sent) + 1)
        t0 = time.monotonic()
        sent[len(sent) + 1] = t0
        pub.publish(msg)
        return time.monotonic() - t0

    base: subprocess.Popen[bytes] | None = None
    try:
        for i in range(freezes):
            base = subprocess.Popen(
                [sys.executable, "-m", "bridges.ros2.sim_base", "--namespace", namespace,
                 "--rate", "100", "--cmd-timeout", "0"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            deadline = time.monotonic() + 30
            while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
                publish()
                time.sleep(_PERIOD)
            for _ in range(20):
                publish()
                time.sleep(_PERIOD)
            os.kill(base.pid, signal.SIGSTOP)
            frozen = time.monotonic()
            first = len(sent) + 1
            blocked = 0.0
            try:
                while time.monotonic() - frozen < 2.0:
                    blocked = max(blocked, publish())
                    time.sleep(_PERIOD)
            finally:
                os.kill(base.pid, signal.SIGCONT)
            last = len(sent)
            for _ in range(10):
                publish()
                time.sleep(_PERIOD)
            base.terminate()
            base.wait(timeout=10)
            base = None
            got: dict[int, float] = {}
            for line in arrivals.read_text().splitlines():
                at, idx = line.split()
                got.setdefault(int(idx), float(at))
            late = max((got[k] - sent[k] for k in range(first, last + 1) if k in got), default=0.0)
            lost = sum(1 for k in range(first, last + 1) if k not in got)
            stalled = blocked > _STALL or late > _STALL or lost > 0
            stalls += stalled
            longest_publish, longest_delivery = (
                max(longest_publish, blocked),
                max(longest_delivery, late),
            )
            print(
                f"  {mode} freeze {i + 1}/{freezes}: publish <= {blocked:.3f} s, delivery <= "
                f"{late:.3f} s, {lost} not delivered{'  STALL' if stalled else ''}",
                flush=True,
            )
    finally:
        if base is not None:
            os.kill(base.pid, signal.SIGCONT)
            base.kill()
            base.wait()
        healthy.terminate()
        try:
            healthy.wait(timeout=10)
        except subprocess.TimeoutExpired:
            healthy.kill()
            healthy.wait()
        node.destroy_node()  # type: ignore[no-untyped-call]
        context.try_shutdown()
    return stalls, longest_publish, longest_delivery


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--freezes", type=int, default=30)
    p.add_argument("--mode", choices=["synchronous", "asynchronous", "both"], default="both")
    args = p.parse_args()
    if os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] != "LOCALHOST":
        print("note: ROS_AUTOMATIC_DISCOVERY_RANGE is not LOCALHOST: discovery multicasts")
    modes = ["synchronous", "asynchronous"] if args.mode == "both" else [args.mode]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in modes:
            results[mode] = run(mode, args.freezes, Path(tmp))
    print(f"frozen cmd_vel reader, {args.freezes} freezes of 2 s, publisher at 20 Hz:")
    for mode, (stalls, publish, delivery) in results.items():
        print(
            f"  {mode:12s} stalls (> {_STALL} s) {stalls:3d} of {args.freezes}; longest "
            f"publish() {publish:.3f} s, longest delivery {delivery:.3f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
