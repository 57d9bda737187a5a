"""The can bridge on real python-can buses: in one process over the virtual interface with the
stand-in base in a thread (the conformance suite, contact, timeouts, DBC errors), and across
processes over udp_multicast inside a private network namespace, where `fedclient train` runs
unchanged with a can [bridge]."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conformance import BridgeConformance

pytest.importorskip("can")
pytest.importorskip("cantools")

import can

from bridges import BridgeTimeoutError, make_bridge
from bridges.real_robot import CanBridge, default_dbc
from bridges.real_robot.sim_base import SimCanBase

PERIOD = 0.1
_channels = itertools.count()


@pytest.fixture
def channel() -> Iterator[str]:
    """A virtual bus with the stand-in base on it, for one test."""
    name = f"fedrl-test-{os.getpid()}-{next(_channels)}"
    bus = can.Bus(interface="virtual", channel=name)
    base = SimCanBase(bus, rate=100.0).start()
    yield name
    base.stop()
    bus.shutdown()


class TestCanBridgeConformance(BridgeConformance):
    @pytest.fixture
    def bridge(self, channel: str) -> Iterator[CanBridge]:
        with CanBridge(interface="virtual", channel=channel, period=PERIOD) as b:
            yield b


def test_bumper_reports_contact_at_the_wall(channel: str) -> None:
    # Prepare: the base starts at the centre of a 4 m square, facing +x
    with CanBridge(interface="virtual", channel=channel, period=PERIOD) as b:
        # Execute: 1.8 m of free run at 1 m/s, then the wall
        states = [b.step(1.0, 0.0) for _ in range(30)]
        last = b.last_command
    # Assert
    hit = next(i for i, s in enumerate(states) if s.collided)
    assert hit >= 10 and states[-1].collided
    assert max(s.x for s in states) < 1.8 + 1e-3
    assert last == (1.0, 0.0)


def test_close_leaves_the_base_stopped(channel: str) -> None:
    with CanBridge(interface="virtual", channel=channel, period=PERIOD) as b:
        for _ in range(3):
            b.step(0.5, 0.5)
    with CanBridge(interface="virtual", channel=channel, period=PERIOD) as watcher:
        state = watcher.state()  # the odometry right after the other bridge's zero command
        assert (state.linear, state.angular) == (0.0, 0.0)


def test_no_base_is_a_clear_timeout() -> None:
    with CanBridge(
        interface="virtual", channel="fedrl-nobody", odom_timeout=0.3, startup_timeout=1.0
    ) as b:
        with pytest.raises(BridgeTimeoutError, match=r"no odometry \(Pose \+ Motion frames\)"):
            b.state()
        with pytest.raises(BridgeTimeoutError, match="odom_timeout"):
            b.step(0.1, 0.0)


def test_dbc_without_a_needed_signal_is_named(tmp_path: Path) -> None:
    text = Path(default_dbc()).read_text().replace(" SG_ contact :", " SG_ bumper :")
    (tmp_path / "other.dbc").write_text(text)
    with pytest.raises(ValueError, match=r"message Motion lacks signals \['contact'\]"):
        make_bridge("can", interface="virtual", channel="x", dbc=str(tmp_path / "other.dbc"))
    with pytest.raises(ValueError, match=r"dbc '/nonexistent\.dbc'"):
        make_bridge("can", interface="virtual", channel="x", dbc="/nonexistent.dbc")
    with pytest.raises(ValueError, match="unknown option 'port'"):
        make_bridge("can", port=1)


_NETNS_SCRIPT = r"""
import json, os, subprocess, sys, time
sys.path[:0] = [{src!r}]
group = "239.74.163.7"
base = subprocess.Popen([sys.executable, "-m", "bridges.real_robot.sim_base",
                         "--channel", group, "--rate", "100"])
try:
    from bridges.real_robot import CanBridge
    from bridges import BridgeTimeoutError
    deadline = time.monotonic() + 20
    with CanBridge(interface="udp_multicast", channel=group, period=0.1) as b:
        while True:
            try:
                b.state(); break
            except BridgeTimeoutError:
                if time.monotonic() > deadline: raise
        states = [b.step(0.5, 0.0) for _ in range(6)]
    train = subprocess.run([sys.executable, "-m", "fedclient.cli", "train", "--config",
                            {config!r}, "--episodes", "2"], capture_output=True, text=True)
    print(json.dumps({{"x": [s.x for s in states], "train_rc": train.returncode,
                      "train_err": train.stderr[-2000:], "train_out": train.stdout}}))
finally:
    base.terminate(); base.wait(10)
"""


def test_across_processes_and_fedclient_train_over_udp_multicast(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip for a private network namespace")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {probe.stderr.decode()[-200:]}")
    # Prepare: a robot file that differs from a simulated robot in its [bridge] only
    config = tmp_path / "robot.toml"
    config.write_text(
        f'[robot]\nid = "can-robot"\nseed = 5\nout = "{tmp_path / "out"}"\n'
        "[train]\neval_episodes = 1\nmax_episode_steps = 6\n"
        "[learner]\nburn_in = 8\nbatch_size = 4\n"
        f"[task]\ncontrol_period = {PERIOD}\n"
        f'[bridge]\ntype = "can"\ninterface = "udp_multicast"\nchannel = "239.74.163.7"\n'
        f"period = {PERIOD}\nodom_timeout = 5.0\n"
    )
    script = tmp_path / "netns.py"
    src = str(Path(__file__).resolve().parents[2])
    script.write_text(_NETNS_SCRIPT.format(src=src, config=str(config)))
    # Execute: inside a network namespace of its own (loopback only, multicast routed to it)
    result = subprocess.run(
        ["unshare", "-n", "sh", "-c",
         "ip link set lo up && ip route add 224.0.0.0/4 dev lo && "
         f'exec "{sys.executable}" "{script}"'],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    # Assert: the base moved 0.05 m per period, and training ran on it
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    steps = [b - a for a, b in itertools.pairwise(out["x"])]
    assert all(abs(d - 0.05) < 0.015 for d in steps[2:]), out["x"]
    assert out["train_rc"] == 0, out["train_err"]
    assert len((tmp_path / "out" / "train.jsonl").read_text().splitlines()) == 2
    float(out["train_out"].strip().splitlines()[-1])


def test_a_described_site_lets_the_task_place_targets_in_its_free_space(channel: str) -> None:
    from fedclient.task import NavigationEnv

    # Prepare: the operator says the base stands in the 'default' layout (odometry frame)
    with CanBridge(interface="virtual", channel=channel, period=PERIOD, layout="default") as b:
        assert b.arena is not None and len(b.arena.obstacles) == 4
        env = NavigationEnv(b, config={"control_period": PERIOD})
        # Execute: episodes start where the robot is; only the target is placed
        targets = []
        for seed in range(5):
            _, info = env.reset(seed=seed)
            targets.append(info["target"])
        env.close()
    # Assert: every target is in free space of that layout
    assert all(b.arena.is_free(x, y, b.robot_radius) for x, y in targets)
    assert len(set(targets)) == 5
    with pytest.raises(ValueError, match="layout must be one of"):
        CanBridge(interface="virtual", channel=channel, layout="moon")
