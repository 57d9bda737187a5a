"""A real base's imperfections (bridges.imperfections) and the sim bridge's domain
randomisation built on them, against real PyBullet physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridges.imperfections import Imperfections, Randomisation


def test_latency_and_acceleration_shape_the_motors_command() -> None:
    imp = Imperfections(latency=0.1, accel=1.0)
    imp.command(0.0, 0.5, 0.0)
    dt = 0.05
    out = [imp.drive(k * dt, dt)[0] for k in range(10)]
    # nothing for 0.1 s, then at most 1 m/s² * 0.05 s more per tick, up to 0.5
    assert out[:2] == [0.0, 0.0]
    assert out[2:8] == pytest.approx([0.05, 0.1, 0.15, 0.2, 0.25, 0.3])
    assert max(out) <= 0.5


def test_odometry_drifts_from_the_true_pose_as_configured() -> None:
    imp = Imperfections(odom_drift=0.05)
    imp.restart()
    # the base truly drives 1 m straight along +x in 10 ticks
    for k in range(11):
        odom = imp.odometry(0.1 * k, 0.0, 0.0, 1.0, 0.0, 0.1)
    x, y, yaw, linear, _ = odom
    # 5% more distance measured, 0.05 rad of heading per metre
    assert math.hypot(x, y) == pytest.approx(1.05, rel=0.02)
    assert yaw == pytest.approx(0.05 * 1.05, rel=0.02)
    assert linear == pytest.approx(1.05)
    ideal = Imperfections()
    assert ideal.odometry(3.0, 4.0, 1.0, 0.2, 0.1, 0.1) == (3.0, 4.0, 1.0, 0.2, 0.1)


def test_randomisation_draws_within_its_ranges_and_checks_them() -> None:
    r = Randomisation(latency=(0.0, 0.12), accel=(1.0, 3.0), friction=(0.7, 1.3))
    rng = np.random.default_rng(0)
    draws = [r.draw(rng) for _ in range(50)]
    assert all(0.0 <= d.latency <= 0.12 and 1.0 <= d.accel <= 3.0 for d, _ in draws)
    assert all(0.7 <= f <= 1.3 for _, f in draws)
    assert len({round(d.latency, 6) for d, _ in draws}) > 40
    assert not Randomisation().active
    with pytest.raises(ValueError, match="latency must be a range"):
        Randomisation(latency=(0.2, 0.1))


def test_the_sim_bridge_lags_and_drifts_when_randomised() -> None:
    pytest.importorskip("pybullet")
    from bridges import Pose2D, make_bridge

    common = {"layout": "empty", "period": 0.2}
    bridges = [
        make_bridge("sim", **common),
        make_bridge("sim", **common, latency=0.1),
        make_bridge("sim", **common, odom_drift=[0.05, 0.05]),
    ]
    try:
        for bridge in bridges:
            bridge.reset(Pose2D(0.0, 0.0, 0.0))
        first = [b.step(0.5, 0.0) for b in bridges]
        for _ in range(6):
            states = [b.step(0.5, 0.0) for b in bridges]
    finally:
        for bridge in bridges:
            bridge.close()
    ideal, late, drifting = states
    # half of the first period passed before the late base's command acted
    assert first[1].x < 0.7 * first[0].x
    assert late.x == pytest.approx(ideal.x - 0.5 * 0.1, abs=0.02)
    # the drifting base drove as the ideal one did but reports 5% more, turning
    assert math.hypot(drifting.x, drifting.y) == pytest.approx(1.05 * ideal.x, rel=0.01)
    assert drifting.yaw == pytest.approx(0.05 * 1.05 * ideal.x, rel=0.1)
    with pytest.raises(ValueError, match="latency must be a number or"):
        make_bridge("sim", latency=[0.0, 0.1, 0.2])
