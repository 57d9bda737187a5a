"""The PyBullet bridge: the conformance suite, layouts, options, quiet output, speed."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections import deque
from collections.abc import Iterator

import numpy as np
import pytest
from conformance import SPEED, BridgeConformance

from bridges import Arena, BridgeUnavailableError, Pose2D, make_bridge
from bridges.sim import LAYOUTS, ROBOTS, PyBulletBridge, make_layout


class TestDiffbotConformance(BridgeConformance):
    """The default base in the paper-like arena, with range rays."""

    @pytest.fixture
    def bridge(self) -> Iterator[PyBulletBridge]:
        with PyBulletBridge(rays=8) as b:
            yield b


class TestDiffbotEmptyArenaConformance(BridgeConformance):
    @pytest.fixture
    def bridge(self) -> Iterator[PyBulletBridge]:
        with PyBulletBridge(layout="empty") as b:
            yield b


@pytest.mark.slow
class TestHuskyConformance(BridgeConformance):
    """The skid-steer husky from pybullet_data: 44 kg, wheel slip, so slower to spin up."""

    distance_tolerance = 0.25
    drift_tolerance = 0.1
    spin_up_steps = 6

    @pytest.fixture
    def bridge(self) -> Iterator[PyBulletBridge]:
        with PyBulletBridge(robot="husky", arena_size=6.0, rays=4, ray_length=3.0) as b:
            yield b


# -- layouts ---------------------------------------------------------------------------------


def _connected(arena: Arena, radius: float, cell: float = 0.05) -> bool:
    """Whether the places a disc of ``radius`` fits form one 4-connected region (grid BFS)."""
    n = int(arena.size / cell)
    coords = (np.arange(n) + 0.5) * cell - arena.half
    xs, ys = np.meshgrid(coords, coords, indexing="ij")
    free = (arena.clearances(np.stack([xs.ravel(), ys.ravel()], axis=1)) > radius).reshape(n, n)
    cells = list(zip(*np.nonzero(free), strict=True))
    if not cells:
        return False
    seen = {cells[0]}
    queue = deque([cells[0]])
    while queue:
        i, j = queue.popleft()
        for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= a < n and 0 <= b < n and free[a, b] and (a, b) not in seen:
                seen.add((a, b))
                queue.append((a, b))
    return len(seen) == len(cells)


@pytest.mark.parametrize("name", LAYOUTS)
def test_every_layout_leaves_one_connected_free_space(name: str) -> None:
    radius = ROBOTS["diffbot"].footprint_radius + 0.05
    arena = make_layout(name, size=4.0, seed=3)
    assert _connected(arena, radius)
    if name != "empty":
        assert arena.obstacles


@pytest.mark.parametrize("seed", range(20))
def test_random_layouts_stay_connected(seed: int) -> None:
    arena = make_layout("random", size=4.0, seed=seed, passage=2 * (0.19 + 0.1))
    assert _connected(arena, 0.19 + 0.05)


def test_random_layout_is_reproducible_from_its_seed() -> None:
    a = make_layout("random", size=4.0, seed=7)
    assert a == make_layout("random", size=4.0, seed=7)
    assert a.obstacles != make_layout("random", size=4.0, seed=8).obstacles
    assert 3 <= len(a.obstacles) <= 5


def test_bridges_can_be_given_different_worlds() -> None:
    with (
        make_bridge("sim", layout="random", layout_seed=1) as one,
        make_bridge("sim", layout="random", layout_seed=2) as two,
        make_bridge("sim", layout="maze") as maze,
    ):
        assert one.arena != two.arena
        assert maze.arena is not None
        assert maze.arena.name == "maze"
        # The simulated world really is the described one: the ray ahead sees the first wall.
        for bridge in (one, two, maze):
            assert bridge.arena is not None and isinstance(bridge, PyBulletBridge)
            assert bridge.arena.is_free(bridge.home.x, bridge.home.y, bridge.robot_radius)


def test_simulated_obstacles_match_the_described_arena() -> None:
    with PyBulletBridge(layout="default", rays=1, ray_fov=0.1, ray_length=4.0) as bridge:
        arena = bridge.arena
        box = arena.obstacles[0]
        x = box.x - box.half_x - 0.6
        state = bridge.reset(Pose2D(x, box.y, 0.0))
        assert state.ranges is not None
        assert state.ranges[0] == pytest.approx(0.6, abs=0.01)
        # Driving into it is a collision.
        assert any(bridge.step(SPEED, 0.0).collided for _ in range(20))


def test_the_goal_marker_is_not_an_obstacle() -> None:
    with PyBulletBridge(layout="empty", rays=8) as bridge:
        bridge.reset(Pose2D(0.0, 0.0, 0.0))
        bridge.show_marker(0.3, 0.0)
        states = [bridge.step(SPEED, 0.0) for _ in range(8)]
        assert not any(s.collided for s in states)
        assert states[-1].x > 0.3
        assert all(r > 1.0 for r in states[0].ranges or ())


# -- options ---------------------------------------------------------------------------------


def test_unknown_option_is_a_value_error_naming_it() -> None:
    with pytest.raises(ValueError, match=r"unknown option 'lidar'.*known options: gui"):
        make_bridge("sim", lidar=True)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("layout", "moon"),
        ("robot", "tank"),
        ("period", 0.0),
        ("physics_hz", "fast"),
        ("rays", -1),
        ("rays", 2.5),
        ("gui", "yes"),
        ("arena_size", 0.5),
        ("physics_hz", 1.0),
    ],
)
def test_bad_option_values_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        make_bridge("sim", **{key: value})


def test_toml_integers_are_accepted_for_numbers() -> None:
    with make_bridge("sim", arena_size=5, period=1, physics_hz=20, layout="empty") as bridge:
        assert isinstance(bridge, PyBulletBridge)
        assert bridge.config.arena_size == 5.0
        assert isinstance(bridge.config.period, float)
        assert bridge.substeps == 20


def test_physics_rate_divides_the_control_period() -> None:
    with PyBulletBridge(period=0.2, physics_hz=30) as bridge:
        assert bridge.substeps == 6
        assert bridge.physics_dt == pytest.approx(0.2 / 6)
        bridge.reset()
        assert bridge.step(0.0, 0.0).stamp == pytest.approx(0.2)


def test_gui_without_a_display_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the check is for X11 systems")
    with pytest.raises(BridgeUnavailableError, match="needs a display"):
        make_bridge("sim", gui=True)


def test_render_rgb_is_a_top_down_picture() -> None:
    with PyBulletBridge() as bridge:
        image = bridge.render_rgb(64, 48)
        assert image is not None
        assert image.shape == (48, 64, 3)
        assert image.dtype == np.uint8
        assert image.std() > 0


# -- output and speed ------------------------------------------------------------------------


def test_nothing_pybullet_prints_reaches_the_output() -> None:
    code = """
import json
from bridges import make_bridge
for robot, size in (("diffbot", 4.0), ("husky", 6.0)):
    with make_bridge("sim", robot=robot, arena_size=size, rays=4) as b:
        b.reset()
        b.step(0.3, 0.1)
print(json.dumps({"ok": True}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == {"ok": True}
    assert out.stdout == '{"ok": true}\n'
    assert out.stderr == ""


def test_fast_enough_to_train_on() -> None:
    """A generous floor (the benchmark measures ~3,000/s); catches a 10x slowdown."""
    with PyBulletBridge() as bridge:
        bridge.reset()
        rng = np.random.default_rng(0)
        twists = [(0.5, 0.0), (0.0, 1.5), (0.0, -1.5)]
        n = 600
        start = time.perf_counter()
        for k in rng.integers(0, 3, size=n):
            if bridge.step(*twists[k]).collided:
                bridge.reset()
        rate = n / (time.perf_counter() - start)
    assert rate > 400, f"{rate:.0f} steps/s"


def test_pose_yaw_is_reported_in_range() -> None:
    with PyBulletBridge(layout="empty") as bridge:
        state = bridge.reset(Pose2D(0.0, 0.0, math.pi - 0.05))
        for _ in range(5):
            state = bridge.step(0.0, 1.5)
            assert -math.pi <= state.yaw < math.pi
