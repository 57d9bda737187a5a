"""The bridge registry and the base class's public-method checks."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conformance import BridgeConformance
from kinematic import KinematicBridge

import bridges
from bridges import (
    BridgeClosedError,
    BridgeError,
    BridgeTimeoutError,
    BridgeUnavailableError,
    Pose2D,
    ResetNotSupportedError,
    available_bridges,
    make_bridge,
    registered_bridges,
)


class TestKinematicBridgeConformance(BridgeConformance):
    """The conformance suite holds on a bridge that is not a simulator and cannot reset."""

    @pytest.fixture
    def bridge(self) -> Iterator[KinematicBridge]:
        with KinematicBridge() as b:
            yield b


@pytest.fixture
def plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An installed distribution declaring two ``fedrl.bridges`` entry points."""
    dist = tmp_path / "fake_robot_plugin-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-robot-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[fedrl.bridges]\n"
        "kinematic = kinematic:KinematicBridge\n"
        "broken = kinematic:NotABridge\n"
        "sim = kinematic:KinematicBridge\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_sim_is_built_in_and_builds_the_pybullet_bridge() -> None:
    assert registered_bridges()["sim"] == "bridges.sim:PyBulletBridge"
    assert "sim" in available_bridges()
    with make_bridge("sim", layout="empty") as bridge:
        from bridges.sim import PyBulletBridge

        assert isinstance(bridge, PyBulletBridge)


def test_unknown_bridge_names_the_registered_ones() -> None:
    with pytest.raises(BridgeUnavailableError, match=r"unknown bridge 'lidarbot'.*sim"):
        make_bridge("lidarbot")


def test_can_without_python_can_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("bridges.real_robot", "bridges.real_robot.bridge"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.setitem(sys.modules, "can", None)
    with pytest.raises(BridgeUnavailableError, match=r"needs the package 'can'.*fedrl\[can\]"):
        make_bridge("can")


def test_missing_dependency_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("bridges.sim", "bridges.sim.bridge"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.setitem(sys.modules, "pybullet", None)  # import now fails as if not installed
    with pytest.raises(BridgeUnavailableError, match=r"needs the package 'pybullet'.*fedrl\[sim\]"):
        make_bridge("sim")


def test_ros2_without_rclpy_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    for module in ("bridges.ros2", "bridges.ros2.bridge"):
        monkeypatch.delitem(sys.modules, module, raising=False)
    monkeypatch.setitem(sys.modules, "rclpy", None)
    with pytest.raises(BridgeUnavailableError, match=r"needs the package 'rclpy'.*fedrl\[ros2\]"):
        make_bridge("ros2")


def test_importing_bridges_imports_no_backend() -> None:
    import subprocess

    code = (
        "import sys, bridges; "
        "print(sorted(m for m in ('pybullet', 'rclpy', 'can') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_entry_point_bridges_are_found_and_built(plugin: Path) -> None:
    assert registered_bridges()["kinematic"] == "kinematic:KinematicBridge"
    assert "kinematic" in available_bridges()
    with make_bridge("kinematic", period=0.1) as bridge:
        assert isinstance(bridge, KinematicBridge)
        assert bridge.period == 0.1


def test_built_in_names_win_over_entry_points(plugin: Path) -> None:
    assert registered_bridges()["sim"] == "bridges.sim:PyBulletBridge"


def test_entry_point_that_is_not_a_bridge_is_refused(plugin: Path) -> None:
    with pytest.raises(BridgeError, match=r"fake-robot-plugin.*not a RobotBridge"):
        make_bridge("broken")


def test_public_api_is_exported() -> None:
    for name in bridges.__all__:
        assert hasattr(bridges, name), name


# -- the base class owns the checks ------------------------------------------------------------


def test_silent_platform_raises_timeout_and_keeps_last_state() -> None:
    with KinematicBridge(answer=False) as bridge:
        with pytest.raises(BridgeTimeoutError, match=r"step_timeout=0.5"):
            bridge.step(0.1, 0.0)
        bridge.answer = True
        assert bridge.step(0.1, 0.0).stamp == pytest.approx(0.2)


def test_reset_on_a_real_robot_says_it_cannot_teleport() -> None:
    with KinematicBridge() as bridge, pytest.raises(ResetNotSupportedError, match="teleport"):
        bridge.reset(Pose2D(1.0, 2.0))


def test_close_runs_the_backend_hook_once() -> None:
    bridge = KinematicBridge()
    bridge.close()
    bridge.close()
    assert bridge.closed_calls == 1
    with pytest.raises(BridgeClosedError):
        bridge.show_marker(0.0, 0.0)


@pytest.mark.parametrize(
    ("key", "value"), [("period", 0.0), ("max_linear", -1.0), ("max_angular", float("nan"))]
)
def test_bad_limits_are_refused_naming_the_key(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=key):
        KinematicBridge(**{key: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_pose_must_be_finite(value: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        Pose2D(value, 0.0)
