"""Task steps per second of the navigation task on the PyBullet bridge, one core.

Runs random actions through ``NavigationEnv`` (resetting on episode end, as training does) with
and without range rays, and prints the physics rate used. ``--json`` prints one JSON object
(nothing pybullet prints reaches the output).

    python bench/bench_sim.py [--steps 20000] [--layout default] [--robot diffbot] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fedclient.task import NavigationConfig, NavigationEnv


def measure(steps: int, rays: int, layout: str, robot: str) -> dict[str, float]:
    """Steps/s over ``steps`` random-action task steps (episode resets included)."""
    config = NavigationConfig(range_rays=rays)
    env = NavigationEnv(config=config, bridge_options={"layout": layout, "robot": robot})
    try:
        rng = np.random.default_rng(0)
        actions = rng.integers(0, 3, size=steps)
        env.reset(seed=0)
        episodes = 0
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(int(a))
            if terminated or truncated:
                episodes += 1
                env.reset()
        elapsed = time.perf_counter() - start
        bridge = env.bridge
        return {
            "rays": rays,
            "steps_per_s": steps / elapsed,
            "episodes": episodes,
            "control_period_s": bridge.period,
            "physics_hz": 1.0 / bridge.physics_dt,  # type: ignore[attr-defined]
            "substeps": bridge.substeps,  # type: ignore[attr-defined]
        }
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--layout", default="default")
    parser.add_argument("--robot", default="diffbot")
    parser.add_argument("--rays", type=int, default=16, help="rays of the with-rays run")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    runs = [measure(args.steps, r, args.layout, args.robot) for r in (0, args.rays)]
    if args.json:
        print(json.dumps({"layout": args.layout, "robot": args.robot, "runs": runs}))
        return
    first = runs[0]
    print(
        f"layout={args.layout} robot={args.robot} control period {first['control_period_s']} s, "
        f"physics {first['physics_hz']:.0f} Hz ({first['substeps']} substeps per step)"
    )
    for run in runs:
        print(
            f"  rays={run['rays']:>2}: {run['steps_per_s']:8.0f} task steps/s "
            f"({run['episodes']} episodes)"
        )


if __name__ == "__main__":
    main()
