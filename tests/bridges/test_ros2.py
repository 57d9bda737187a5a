"""The ros2 bridge over real DDS: rclpy talking to a stand-in base (bridges.ros2.sim_base) that
runs in its own process, as a robot would. The conformance suite, ranges from a LaserScan,
contact from a bumper topic, a clear timeout when no robot answers, and the navigation task and
learner running unchanged on it."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
from conformance import BridgeConformance

# Discovery stays on this machine even when pytest runs outside tox (rclpy reads it at init).
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
pytest.importorskip("rclpy")

from ros_helpers import ENV, PERIOD, Base

from bridges import BridgeTimeoutError, make_bridge
from bridges.ros2 import Ros2Bridge
from bridges.ros2.bridge import yaw_of
from bridges.ros2.scan import scan_ranges


@pytest.fixture
def base(tmp_path: Path) -> Iterator[Base]:
    b = Base(tmp_path)
    yield b
    b.stop()


class TestRos2BridgeConformance(BridgeConformance):
    """The shared contract, on a robot that cannot reset and whose clock is the wall's."""

    @pytest.fixture
    def bridge(self, base: Base) -> Iterator[Ros2Bridge]:
        with base.bridge(rays=8, scan_topic="scan", contact_topic="contact") as b:
            yield b


def test_ranges_come_from_the_scan_and_contact_from_the_bumper(base: Base) -> None:
    # Prepare: the base starts at the centre of a 4 m walled square, facing +x
    with base.bridge(rays=4, scan_topic="scan", contact_topic="contact", ray_length=3.0) as b:
        start = b.step(0.0, 0.0)
        # Assert: 2 m to the wall in each of the 4 directions
        assert b.range_angles == pytest.approx((0.0, math.pi / 2, -math.pi, -math.pi / 2))
        assert start.ranges == pytest.approx((2.0, 2.0, 2.0, 2.0), abs=0.05)
        assert not start.collided
        # Execute: drive at the +x wall (1.8 m of free run for a 0.2 m base) until stopped
        states = [b.step(1.0, 0.0) for _ in range(30)]
    hit = next(i for i, s in enumerate(states) if s.collided)
    assert hit >= 10  # 1.8 m at 1 m/s takes ~18 periods of 0.1 s
    ranges = states[hit].ranges
    assert ranges is not None and ranges[0] < 0.3
    assert max(s.x for s in states) < 2.0 - 0.2 + 1e-6


def test_no_robot_is_a_clear_timeout(tmp_path: Path) -> None:
    with Ros2Bridge(
        namespace="/nobody_here", period=PERIOD, odom_timeout=0.3, startup_timeout=1.0
    ) as b:
        with pytest.raises(BridgeTimeoutError, match=r"no odometry on '/nobody_here/odom'"):
            b.state()
        with pytest.raises(BridgeTimeoutError, match="odom_timeout"):
            b.step(0.1, 0.0)


def test_bad_options_name_the_key() -> None:
    with pytest.raises(ValueError, match=r"rays.*needs scan_topic"):
        make_bridge("ros2", rays=8)
    with pytest.raises(ValueError, match="unknown option 'topic'"):
        make_bridge("ros2", topic="x")


def test_scan_lookup_and_yaw() -> None:
    scan = SimpleNamespace(
        ranges=[1.0, math.inf, 0.01, 2.5], angle_min=-math.pi / 2,
        angle_increment=math.pi / 2, range_min=0.05, range_max=2.0,
    )  # fmt: skip
    # -pi/2 -> 1.0; 0 -> inf (nothing); pi/2 -> below range_min (invalid); pi -> beyond max
    got = scan_ranges(scan, (-math.pi / 2, 0.0, math.pi / 2, math.pi, 0.2), limit=1.5)
    assert got == (1.0, 1.5, 1.5, 1.5, 1.5)
    half = math.sin(0.3)
    q = SimpleNamespace(x=0.0, y=0.0, z=half, w=math.cos(0.3))
    assert yaw_of(q) == pytest.approx(0.6)


def test_navigation_task_and_learner_run_unchanged_on_ros2(base: Base, tmp_path: Path) -> None:
    # Prepare: a robot file whose only difference from a simulated robot is its [bridge]
    config = tmp_path / "robot.toml"
    config.write_text(
        f'[robot]\nid = "ros-robot"\nseed = 3\nout = "{tmp_path / "out"}"\n'
        "[train]\neval_episodes = 1\nmax_episode_steps = 6\n"
        "[learner]\nburn_in = 8\nbatch_size = 4\n"
        f"[task]\ncontrol_period = {PERIOD}\nrange_rays = 8\n"
        f'[bridge]\ntype = "ros2"\nnamespace = "{base.namespace}"\nperiod = {PERIOD}\n'
        'scan_topic = "scan"\ncontact_topic = "contact"\nodom_timeout = 5.0\nrays = 8\n'
    )
    base.bridge().close()  # the base is up
    # Execute: the real command line, two short training episodes and one evaluation
    result = subprocess.run(
        [sys.executable, "-m", "fedclient.cli", "train", "--config", str(config), "--episodes",
         "2"],
        env=ENV, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    # Assert
    assert result.returncode == 0, result.stderr[-3000:]
    rows = (tmp_path / "out" / "train.jsonl").read_text().splitlines()
    assert len(rows) == 2
    assert (tmp_path / "out" / "model.npz").exists()
    float(result.stdout.strip().splitlines()[-1])  # the mean return, as with the sim bridge
