"""The ROS 2 bridge's own DDS participant publishes asynchronously (see
``bridges.ros2.bridge.asynchronous_publication`` for the stall it avoids)."""

from __future__ import annotations

import glob
import os

import pytest

pytest.importorskip("rclpy")

import rclpy

from bridges.ros2 import Ros2Bridge
from bridges.ros2.bridge import PUBLICATION_MODE_VARIABLE, asynchronous_publication

_VARIABLE = PUBLICATION_MODE_VARIABLE


def _async_writer_threads() -> int:
    """Threads of this process that Fast DDS names for asynchronous sending
    (``dds.asyn.<participant>.<index>``, its documented thread names): one per participant,
    and one more per participant in asynchronous publication mode."""
    names = []
    for task in glob.glob("/proc/self/task/*/comm"):
        try:
            with open(task) as fh:
                names.append(fh.read().strip())
        except OSError:  # (a thread that ended meanwhile)
            continue
    return sum(1 for n in names if n.startswith("dds.asyn."))


def test_the_mode_is_set_for_the_block_only_and_a_users_choice_is_kept(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(_VARIABLE, raising=False)
    with asynchronous_publication():
        assert os.environ[_VARIABLE] == "ASYNCHRONOUS"
    assert _VARIABLE not in os.environ
    monkeypatch.setenv(_VARIABLE, "SYNCHRONOUS")
    with asynchronous_publication():
        assert os.environ[_VARIABLE] == "SYNCHRONOUS"
    assert os.environ[_VARIABLE] == "SYNCHRONOUS"


def test_the_bridges_participant_publishes_asynchronously(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Prepare: a plain node's participant (synchronous, rmw_fastrtps's default) for comparison
    monkeypatch.delenv(_VARIABLE, raising=False)
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        before = _async_writer_threads()
        node = rclpy.create_node("fedrl_plain_probe", context=context)
        from geometry_msgs.msg import Twist

        node.create_publisher(Twist, "fedrl_probe_cmd_vel", 10)
        plain = _async_writer_threads() - before
        # Execute: a bridge (its cmd_vel publisher is made when it starts)
        before = _async_writer_threads()
        with Ros2Bridge(namespace="/fedrl_publication_probe", startup_timeout=0.5):
            bridge = _async_writer_threads() - before
    finally:
        context.try_shutdown()
    # Assert: the bridge's participant has the extra sending thread of asynchronous mode,
    # the plain one does not; the process's environment is left as it was
    assert plain == 1, plain
    assert bridge >= 2, bridge
    assert _VARIABLE not in os.environ
