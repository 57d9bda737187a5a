"""The DDQN vs PPO figure of docs/RESULTS.md, from the runs of experiments/learners.sh.

    python experiments/learners_figure.py RUNS/learners docs/results/learners

Reads every run under RUNS/learners (``seed-S/<group>/``: fedsim results), and writes into the
output directory ``learners.png`` and ``learners.json``:

* sample efficiency: each robot's training success (the share of its last 50 episodes that
  reached the goal) against the environment steps it has taken, averaged over a fleet's 3
  robots, then the median and range over seeds at every step count (drawn only as far as
  every robot of every seed got: robots that reach the goal sooner take fewer steps);
* the steps each robot needed before that success first reached 80% (median and range);
* the final model's greedy success: every robot's 200 evaluation episodes, pooled over the
  seeds, with a 95% Wilson interval, and each seed's own rate.
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fedsim.report.summary import by_group, discover, success_rate, wilson

WINDOW = 50
"""Episodes of the training-success moving window."""
THRESHOLD = 0.8
"""The training success whose first crossing measures sample efficiency."""
POINTS = 101
"""Step counts at which the curves are sampled (up to the longest robot's)."""
LABELS = {
    "ddqn-local": "DDQN, alone",
    "ddqn-fedavg": "DDQN, 3 robots FedAvg",
    "ppo-local": "PPO, alone",
    "ppo-fedavg": "PPO, 3 robots FedAvg",
    "ppo-continuous-local": "PPO continuous, alone",
    "ppo-continuous-fedavg": "PPO continuous, 3 robots FedAvg",
}


def _train_rows(agent_dir: Path) -> list[dict[str, Any]]:
    path = agent_dir / "train.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _curve(rows: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(cumulative steps, success over the last WINDOW episodes) after every episode."""
    steps = np.cumsum([r["steps"] for r in rows])
    goals = np.array([r["outcome"] == "goal" for r in rows], dtype=float)
    c = np.cumsum(np.insert(goals, 0, 0.0))
    idx = np.arange(1, len(goals) + 1)
    lo = np.maximum(idx - WINDOW, 0)
    return steps, (c[idx] - c[lo]) / (idx - lo)


def _steps_to(steps: np.ndarray, success: np.ndarray) -> float:
    """Steps at the first episode whose window (full) reached THRESHOLD; inf if none did."""
    hit = np.flatnonzero((success >= THRESHOLD) & (np.arange(len(success)) >= WINDOW - 1))
    return float(steps[hit[0]]) if hit.size else float("inf")


def _agents(run: Path) -> list[Path]:
    return sorted(p for p in (run / "agents").iterdir() if (p / "train.jsonl").exists())


def _mean_steps(root: Path, configs: list[Any]) -> float:
    """Training steps per robot, averaged over every robot of ``configs``."""
    totals = [
        sum(r["steps"] for r in _train_rows(a)) for c in configs for a in _agents(root / c.name)
    ]
    return float(np.mean(totals))


def _nan_to_none(values: np.ndarray) -> list[float | None]:
    return [None if np.isnan(v) else float(v) for v in values]


def collect(root: Path) -> dict[str, Any]:
    """Every group's curves (per seed, fleet-averaged), steps-to-threshold and evaluation."""
    configs_all = discover(root)
    longest = max(
        sum(r["steps"] for r in _train_rows(a)) for c in configs_all for a in _agents(root / c.name)
    )
    grid = np.linspace(0, longest, POINTS)
    out: dict[str, Any] = {}
    for group, configs in by_group(configs_all).items():
        curves, reach, per_seed = [], [], []
        for config in configs:
            fleet = []
            for agent in _agents(root / config.name):
                steps, success = _curve(_train_rows(agent))
                fleet.append(np.interp(grid, steps, success, left=np.nan, right=np.nan))
                reach.append(_steps_to(steps, success))
            curves.append(np.mean(fleet, axis=0))  # NaN beyond any robot's last step
            per_seed.append(success_rate(config.rows))
        rows = [r for c in configs for r in c.rows]
        goals = sum(r["outcome"] == "goal" for r in rows)
        low, high = wilson(goals, len(rows))
        finite = [r for r in reach if np.isfinite(r)]
        out[group] = {
            "label": LABELS.get(group, group),
            "seeds": len(configs),
            "eval_episodes": len(rows),
            "greedy_success": goals / len(rows) if rows else 0.0,
            "greedy_success_ci95": [low, high],
            "greedy_success_per_seed": per_seed,
            "mean_training_steps_per_robot": _mean_steps(root, configs),
            "steps_to_80pct": {
                "median": float(np.median(reach)) if reach else float("inf"),
                "min": float(min(reach)) if reach else float("inf"),
                "max": float(max(reach)) if reach else float("inf"),
                "robots_reaching": len(finite),
                "robots": len(reach),
            },
            "curve": _bands(grid, np.array(curves)),
        }
    return out


def _bands(grid: np.ndarray, curves: np.ndarray) -> dict[str, list[float | None]]:
    """Median and range over seeds at every grid point (None where a seed did not get that
    far)."""
    return {
        "steps": grid.tolist(),
        "median": _nan_to_none(np.median(curves, axis=0)),
        "min": _nan_to_none(np.min(curves, axis=0)),
        "max": _nan_to_none(np.max(curves, axis=0)),
    }


def plot(groups: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"ddqn": "tab:blue", "ppo": "tab:orange", "ppo-continuous": "tab:green"}
    fig, (curves, bars) = plt.subplots(1, 2, figsize=(13, 4.8), width_ratios=[3, 2])
    names = [g for g in LABELS if g in groups] + [g for g in groups if g not in LABELS]
    seeds = max(g["seeds"] for g in groups.values())
    for name in names:
        g = groups[name]
        learner, _, kind = name.rpartition("-")
        colour = colours.get(learner, "grey")
        style = "-" if kind == "fedavg" else "--"
        steps = np.array(g["curve"]["steps"]) / 1000
        band = {k: np.array(g["curve"][k], dtype=float) for k in ("median", "min", "max")}
        curves.plot(steps, band["median"], style, color=colour, label=g["label"])
        curves.fill_between(steps, band["min"], band["max"], color=colour, alpha=0.12)
    curves.set(
        xlabel="environment steps per robot (thousands)",
        ylabel=f"training success, last {WINDOW} episodes",
        title=f"Sample efficiency (median and range over {seeds} seeds)",
        ylim=(0, 1.02),
    )
    curves.axhline(THRESHOLD, color="grey", lw=0.6, ls=":")
    curves.legend(loc="lower right", fontsize=8)
    x = np.arange(len(names))
    for i, name in enumerate(names):
        g = groups[name]
        learner, _, kind = name.rpartition("-")
        low, high = g["greedy_success_ci95"]
        rate = g["greedy_success"]
        colour = colours.get(learner, "grey")
        bars.bar(i, rate, color=colour, alpha=0.85 if kind == "fedavg" else 0.45)
        bars.errorbar(i, rate, yerr=[[rate - low], [high - rate]], color="black", capsize=4)
        per_seed = g["greedy_success_per_seed"]
        bars.plot([i] * len(per_seed), per_seed, "k.", ms=5)
    ticks = [groups[n]["label"].replace("PPO continuous", "PPO cont.") for n in names]
    bars.set_xticks(x, [t.replace(", ", "\n").replace(" FedAvg", "\nFedAvg") for t in ticks],
                    fontsize=7)  # fmt: skip
    bars.set(ylabel="greedy success (pooled, 95% Wilson; dots: seeds)", ylim=(0, 1.02),
             title="Final model, 200 evaluation episodes per robot")  # fmt: skip
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=90)
    plt.close(fig)
    from PIL import Image  # (matplotlib's own dependency)

    with Image.open(buffer) as image:  # a palette PNG: a few tens of kB in the repository
        image.convert("RGB").quantize(colors=64).save(path, optimize=True)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    root, out = Path(argv[0]), Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    groups = collect(root)
    (out / "learners.json").write_text(json.dumps(groups, indent=1) + "\n")
    plot(groups, out / "learners.png")
    for name, g in groups.items():
        reach = g["steps_to_80pct"]
        print(
            f"{name:24s} greedy {g['greedy_success']:.3f} "
            f"[{g['greedy_success_ci95'][0]:.3f}, {g['greedy_success_ci95'][1]:.3f}] "
            f"seeds {[round(s, 3) for s in g['greedy_success_per_seed']]} "
            f"steps->80% median {reach['median']:.0f} ({reach['robots_reaching']}/"
            f"{reach['robots']} robots) train steps/robot {g['mean_training_steps_per_robot']:.0f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
