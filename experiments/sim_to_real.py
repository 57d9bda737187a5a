"""Sim-to-real: a fleet's model trained in PyBullet, evaluated unchanged through the ROS 2 bridge
on a ROS 2 robot (the PyBullet arena behind ROS 2 topics) with a real base's imperfections.

    python experiments/sim_to_real.py --train runs/s2r-seed0 --out docs/results/sim_to_real \\
        [--episodes 200] [--agent agent-1] [--conditions simulation,ros2-ideal,...]

``--train`` is a fedsim results directory (``fedsim --agents 3 --out DIR``). Its agent's final
model (the fleet's global model) is evaluated greedily ``--episodes`` times per condition with
``fedclient eval``, under the robot file fedsim wrote for the agent, with only ``[bridge]``
changed:

* ``simulation``: the ``sim`` bridge it trained on, without domain randomisation if it
  trained with some (random spawn places: the simulator teleports the robot to each
  episode's start);
* ``ros2-*``: a ``python -m bridges.ros2.sim_base --world pybullet --clock --strict`` robot of
  the same layout, driven through the ``ros2`` bridge on its clock with stamped commands. The
  robot cannot teleport: each episode starts where the last one ended (after a collision, once
  the bridge has backed away from the obstacle), as on a real base. The conditions add
  command latency, acceleration limits, odometry noise and drift (:data:`CONDITIONS`).

A stuck robot (one the bridge's recovery cannot get clear) asks for an operator, as on a real
base; the stand-in plays one who comes after :data:`OPERATOR_DELAY` seconds and carries it to
a free place, and the summary counts these interventions.

Writes ``OUT/summary.json`` (per condition: outcome rates with 95% Wilson intervals, mean
steps, operator interventions, wall time), ``OUT/sim_to_real.png`` and prints a Markdown table.
Each condition's summary is kept as it finishes (``OUT/NAME/summary.json``): a rerun skips the
conditions already done.

    python experiments/sim_to_real.py --pool runs/s2r-eval-seed0 runs/s2r-eval-seed1 ... \
        --out docs/results/sim_to_real

pools several such directories (one per training seed): outcome counts summed, intervals over
the pooled episodes, and each seed's success rate kept beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from fedsim.report import wilson
from fedsim.specs import FleetSpec, ros2_bridge, standin_args, toml_section

_REAL_50 = {"latency": 0.05, "accel": 1.5, "angular_accel": 6.0, "odom_noise": 0.02}
_REAL_100 = {**_REAL_50, "latency": 0.1}
_FIX = {"pose_rate": 5.0, "pose_noise": 0.02}
CONDITIONS: dict[str, dict[str, float]] = {
    "simulation": {},
    "ros2-ideal": {},
    "ros2-50ms": _REAL_50,
    "ros2-100ms": _REAL_100,
    "ros2-100ms-drift": {**_REAL_100, "odom_drift": 0.01},
    "ros2-50ms-localised": {**_REAL_50, **_FIX},
    "ros2-100ms-localised": {**_REAL_100, **_FIX},
    "ros2-100ms-drift-localised": {**_REAL_100, "odom_drift": 0.01, **_FIX},
    "ros2-latency-100ms": {"latency": 0.1},
    "ros2-accel": {"accel": 1.5, "angular_accel": 6.0},
    "ros2-noise": {"odom_noise": 0.02},
}
"""Each ROS 2 condition's stand-in options: latency (s), accelerations (m/s², rad/s²),
relative odometry noise, odometry drift (scale error, and rad of heading per metre); with
``pose_rate`` the stand-in also plays a localisation system (a map-frame fix on ``amcl_pose``
at that rate, with ``pose_noise`` m / rad of noise) and the bridge uses it (``pose_topic``)."""
RANDOMISATION_KEYS = ("latency", "accel", "angular_accel", "odom_noise", "odom_drift", "friction")
"""The sim bridge's domain-randomisation options (a model trained with them is compared with
the nominal simulator all the same)."""
ENV = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "OMP_NUM_THREADS": "1"}
OPERATOR_DELAY = 5.0
"""Seconds after which the stand-in's operator comes to a robot that asks for one."""
OUTCOMES = ("goal", "collision", "timeout", "interrupted")


def evaluate(
    name: str, robot: dict[str, Any], model: Path, out: Path, episodes: int
) -> dict[str, Any]:
    """Evaluate ``model`` under condition ``name``; returns its summary (kept in
    ``OUT/NAME/summary.json``, and read from there when a previous run finished it)."""
    done = out / name / "summary.json"
    if done.exists():
        kept: dict[str, Any] = json.loads(done.read_text())
        if kept.get("episodes") == episodes:
            return kept
    sections = {k: dict(v) for k, v in robot.items() if k != "server"}
    task = sections.get("task", {})
    layout = sections["bridge"].get("layout", "default")
    seed = int(sections["bridge"].get("layout_seed", 0))
    standin = None
    if name == "simulation":  # the nominal simulator: no domain randomisation
        sections["bridge"] = {
            k: v for k, v in sections["bridge"].items() if k not in RANDOMISATION_KEYS
        }
    else:
        namespace = f"/s2r_{os.getpid()}_{name.replace('-', '_')}"
        spec = FleetSpec(name=name, bridge_type="ros2", task=task, standin=CONDITIONS[name])
        sections["bridge"] = ros2_bridge(spec, layout, seed, namespace)
        # A loaded machine can starve the lockstep simulator for over a second of wall time,
        # which the bridge takes for a stopped clock after max(1 s, odom_timeout); in simulated
        # time odometry is never late here, so a longer odom_timeout changes nothing else.
        sections["bridge"]["odom_timeout"] = 5.0
        log = open(out / f"{name}-robot.log", "wb")  # noqa: SIM115 - closed in finally
        standin = subprocess.Popen(
            [sys.executable, "-m", *standin_args(spec, layout, seed, namespace),
             "--operator", str(OPERATOR_DELAY)],
            env=ENV, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    config = out / f"{name}.toml"
    config.write_text("\n".join(toml_section(k, v) for k, v in sections.items()))
    started = time.monotonic()
    try:
        result = subprocess.run(
            [sys.executable, "-m", "fedclient.cli", "eval", "--config", str(config), "--model",
             str(model), "--episodes", str(episodes), "--out", str(out / name)],
            env=ENV, capture_output=True, text=True,
        )  # fmt: skip
    finally:
        if standin is not None:
            standin.terminate()
            standin.wait(timeout=30)
            log.close()
    if result.returncode != 0:
        raise RuntimeError(f"{name}: fedclient eval failed: {result.stderr[-2000:]}")
    rows = [json.loads(line) for line in (out / name / "eval.jsonl").read_text().splitlines()]
    n = len(rows)
    summary: dict[str, Any] = {"episodes": n, "wall_seconds": time.monotonic() - started}
    summary.update(_rates({o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}, n))
    summary["mean_steps"] = sum(r["steps"] for r in rows) / n
    summary["operator_interventions"] = (
        0 if standin is None else (out / f"{name}-robot.log").read_text().count("operator carried")
    )
    summary["standin"] = CONDITIONS[name]
    done.write_text(json.dumps(summary, indent=2))
    return summary


def _rates(counts: dict[str, int], n: int) -> dict[str, dict[str, float]]:
    rates = {}
    for outcome, k in counts.items():
        low, high = wilson(k, n)
        rates[outcome] = {"rate": k / n, "ci95_low": low, "ci95_high": high}
    return rates


def pool(dirs: list[Path]) -> dict[str, dict[str, Any]]:
    """The conditions every one of ``dirs`` holds, their outcomes pooled over them."""
    runs = [json.loads((d / "summary.json").read_text()) for d in dirs]
    names = [n for n in runs[0] if all(n in r for r in runs[1:])]
    pooled: dict[str, dict[str, Any]] = {}
    for name in names:
        parts = [r[name] for r in runs]
        n = sum(p["episodes"] for p in parts)
        counts = {o: round(sum(p[o]["rate"] * p["episodes"] for p in parts)) for o in OUTCOMES}
        pooled[name] = {
            "episodes": n,
            "seeds": len(parts),
            **_rates(counts, n),
            "per_seed_goal": [p["goal"]["rate"] for p in parts],
            "mean_steps": sum(p["mean_steps"] * p["episodes"] for p in parts) / n,
            "operator_interventions": sum(p.get("operator_interventions", 0) for p in parts),
            "standin": parts[0]["standin"],
        }
    return pooled


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train", type=Path, help="a fedsim results directory")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--agent", default="agent-1")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--pool", type=Path, nargs="+", help="pool these results directories instead")
    args = p.parse_args(argv)
    if args.pool:
        return _report(pool(args.pool), args.out)
    if args.train is None:
        p.error("--train is required (or --pool)")
    names = args.conditions.split(",")
    unknown = sorted(set(names) - set(CONDITIONS))
    if unknown:
        p.error(f"unknown conditions {unknown}; known: {', '.join(CONDITIONS)}")
    robot = tomllib.loads((args.train / "configs" / f"{args.agent}.toml").read_text())
    model = args.train / "agents" / args.agent / "model.npz"
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in names:
        results[name] = evaluate(name, robot, model, args.out, args.episodes)
        goal = results[name]["goal"]
        print(
            f"{name}: success {goal['rate']:.1%} [{goal['ci95_low']:.1%}, {goal['ci95_high']:.1%}]"
            f" in {results[name]['wall_seconds']:.0f} s",
            file=sys.stderr,
            flush=True,
        )
    return _report(results, args.out)


def _report(results: dict[str, dict[str, Any]], out: Path) -> int:
    reference = results.get("simulation", {}).get("goal", {}).get("rate")
    for summary in results.values():
        if reference:
            summary["kept_of_simulation"] = summary["goal"]["rate"] / reference
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    _table(results)
    _figure(results, out / "sim_to_real.png")
    return 0


def _table(results: dict[str, dict[str, Any]]) -> None:
    print("| condition | success (95% CI) | collision | timeout | interrupted | kept | operator |")
    print("|---|---|---|---|---|---|---|")
    for name, s in results.items():
        g = s["goal"]
        kept = f"{s['kept_of_simulation']:.0%}" if "kept_of_simulation" in s else "-"
        print(
            f"| {name} | {g['rate']:.1%} ({g['ci95_low']:.1%}-{g['ci95_high']:.1%}) | "
            f"{s['collision']['rate']:.1%} | {s['timeout']['rate']:.1%} | "
            f"{s['interrupted']['rate']:.1%} | {kept} | {s.get('operator_interventions', 0)} |"
        )


def _figure(results: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    rates = [results[n]["goal"]["rate"] * 100 for n in names]
    low = [r - results[n]["goal"]["ci95_low"] * 100 for r, n in zip(rates, names, strict=True)]
    high = [results[n]["goal"]["ci95_high"] * 100 - r for r, n in zip(rates, names, strict=True)]
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    ax.bar(names, rates, yerr=[low, high], capsize=4, color="#4477aa")
    for i, n in enumerate(names):  # each training seed's own rate, when pooled
        seeds = results[n].get("per_seed_goal", [])
        ax.plot([i] * len(seeds), [100 * r for r in seeds], "o", ms=3, c="#ee6677", zorder=3)
    plt.setp(ax.get_xticklabels(), rotation=30, ha="right", fontsize=8)
    if "simulation" in results:
        ax.axhline(0.9 * rates[names.index("simulation")], ls="--", c="grey", lw=1)
        ax.text(len(names) - 0.5, 0.9 * rates[names.index("simulation")] - 1, "90% of sim",
                ha="right", va="top", fontsize=8, color="grey",
                bbox={"fc": "white", "ec": "none", "pad": 1})  # fmt: skip
    ax.set_ylabel("greedy success, %")
    ax.set_ylim(0, 100)
    ax.set_title("a PyBullet-trained fleet model, evaluated through ROS 2", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
