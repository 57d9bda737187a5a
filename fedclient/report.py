"""The report of a ``fedsim`` results directory: ``summary.json``, ``report.md``, ``figures/``.

A results directory holds one configuration (``fedsim.json`` at its top) or several (one per
subdirectory, as ``fedsim paper`` writes). For each configuration the report shows what the
paper shows (Figure 4: evaluation rewards, normalised, 20-episode moving average; Figure 5:
the distribution of evaluation rewards; Figure 6: mean steps vs mean reward; Table 1: the
variance of normalised evaluation rewards) and what it does not: success, collision and timeout
rates with 95% Wilson confidence intervals over the evaluation episodes of all agents.

Normalisation (the paper says only "all the rewards were normalized"): min-max over the
evaluation rewards of every configuration in the directory, so variances are comparable.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

WINDOW = 20
OUTCOMES = ("goal", "collision", "timeout")


@dataclass
class Agent:
    name: str
    train_returns: list[float]
    eval_rows: list[dict[str, Any]]
    extra_evals: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


@dataclass
class Config:
    name: str
    spec: dict[str, Any]
    agents: list[Agent]

    def eval_rewards(self) -> np.ndarray:
        return np.array([r["reward"] for a in self.agents for r in a.eval_rows], dtype=float)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def load_config(path: Path) -> Config:
    spec = json.loads((path / "fedsim.json").read_text())
    agents = []
    for agent_dir in sorted((path / "agents").iterdir()):
        if not agent_dir.is_dir():
            continue
        extra = {
            d.name.removeprefix("eval-"): _jsonl(d / "eval.jsonl")
            for d in sorted(agent_dir.glob("eval-*"))
            if d.is_dir()
        }
        agents.append(
            Agent(
                name=agent_dir.name,
                train_returns=[r["return"] for r in _jsonl(agent_dir / "train.jsonl")],
                eval_rows=_jsonl(agent_dir / "eval.jsonl"),
                extra_evals=extra,
            )
        )
    name = spec["name"] if spec["name"] != "." else path.name
    return Config(name=name, spec=spec, agents=agents)


def discover(root: Path) -> list[Config]:
    """The configurations under ``root`` (itself, or its subdirectories)."""
    if (root / "fedsim.json").exists():
        return [load_config(root)]
    found = [load_config(d) for d in sorted(root.iterdir()) if (d / "fedsim.json").exists()]
    if not found:
        raise ValueError(f"{root}: no fedsim results (no fedsim.json) found")
    return found


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 0.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def moving_average(
    values: Sequence[float] | npt.NDArray[np.float64], window: int = WINDOW
) -> npt.NDArray[np.float64]:
    """Trailing mean over up to ``window`` points (shorter at the start)."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(idx - window, 0)
    return np.asarray((c[idx] - c[lo]) / (idx - lo), dtype=np.float64)


def outcome_rates(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    n = len(rows)
    out = {}
    for outcome in OUTCOMES:
        k = sum(r["outcome"] == outcome for r in rows)
        lo, hi = wilson(k, n)
        out[outcome] = {"rate": k / n if n else 0.0, "ci95_low": lo, "ci95_high": hi}
    return out


def summarize(configs: Sequence[Config]) -> dict[str, Any]:
    pooled = np.concatenate([c.eval_rewards() for c in configs]) if configs else np.array([])
    lo, hi = (float(pooled.min()), float(pooled.max())) if pooled.size else (0.0, 1.0)
    span = hi - lo or 1.0
    result: dict[str, Any] = {"normalisation": {"min": lo, "max": hi}, "configurations": {}}
    for c in configs:
        rewards = c.eval_rewards()
        rows = [r for a in c.agents for r in a.eval_rows]
        entry: dict[str, Any] = {
            "agents": len(c.agents),
            "federated": c.spec.get("federated", True),
            "strategy": c.spec.get("strategy") if c.spec.get("federated", True) else None,
            "eval_episodes": len(rows),
            "mean_reward": float(rewards.mean()) if rewards.size else 0.0,
            "mean_steps": float(np.mean([r["steps"] for r in rows])) if rows else 0.0,
            "normalised_reward_variance": float(np.var((rewards - lo) / span))
            if rewards.size
            else 0.0,
            "outcomes": outcome_rates(rows),
            "per_agent": {
                a.name: {
                    "mean_reward": float(np.mean([r["reward"] for r in a.eval_rows]))
                    if a.eval_rows
                    else 0.0,
                    "mean_steps": float(np.mean([r["steps"] for r in a.eval_rows]))
                    if a.eval_rows
                    else 0.0,
                    "success_rate": float(np.mean([r["outcome"] == "goal" for r in a.eval_rows]))
                    if a.eval_rows
                    else 0.0,
                    "train_episodes": len(a.train_returns),
                    "extra_evals": {
                        layout: outcome_rates(rows_) for layout, rows_ in a.extra_evals.items()
                    },
                }
                for a in c.agents
            },
        }
        wall = c.spec.get("_wall_seconds")
        if wall is not None:
            entry["wall_seconds"] = wall
        result["configurations"][c.name] = entry
    return result


def _figures(configs: Sequence[Config], figdir: Path, norm: dict[str, float]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir.mkdir(parents=True, exist_ok=True)
    lo, span = norm["min"], (norm["max"] - norm["min"]) or 1.0
    names = []

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for c in configs:
        for a in c.agents:
            ax.plot(moving_average(a.train_returns), label=f"{c.name} / {a.name}", lw=1)
    ax.set(
        xlabel="training episode",
        ylabel=f"return ({WINDOW}-episode moving average)",
        title="Training reward curves",
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(figdir / "training_curves.png", dpi=110)
    plt.close(fig)
    names.append("training_curves.png")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for c in configs:
        for a in c.agents:
            r = (np.array([row["reward"] for row in a.eval_rows]) - lo) / span
            ax.plot(moving_average(r), label=f"{c.name} / {a.name}", lw=1)
    ax.set(
        xlabel="evaluation episode",
        ylabel="normalised reward (20-point moving average)",
        title="Figure 4: evaluation rewards",
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(figdir / "fig4_eval_rewards.png", dpi=110)
    plt.close(fig)
    names.append("fig4_eval_rewards.png")

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for c in configs:
        r = (c.eval_rewards() - lo) / span
        if r.size:
            ax.hist(r, bins=20, range=(0, 1), alpha=0.4, density=True, label=c.name)
            mu, sd = float(r.mean()), float(r.std()) or 1e-3
            xs = np.linspace(0, 1, 200)
            ax.plot(xs, np.exp(-0.5 * ((xs - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi)))
    ax.set(
        xlabel="normalised evaluation reward",
        ylabel="density",
        title="Figure 5: distribution of evaluation rewards (with normal fit)",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(figdir / "fig5_reward_distribution.png", dpi=110)
    plt.close(fig)
    names.append("fig5_reward_distribution.png")

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for c in configs:
        rows = [r for a in c.agents for r in a.eval_rows]
        if rows:
            ax.scatter(
                np.mean([r["steps"] for r in rows]),
                np.mean([r["reward"] for r in rows]),
                s=60,
                label=c.name,
            )
    ax.set(
        xlabel="mean steps per evaluation episode",
        ylabel="mean evaluation reward",
        title="Figure 6: mean steps vs mean reward",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(figdir / "fig6_steps_vs_reward.png", dpi=110)
    plt.close(fig)
    names.append("fig6_steps_vs_reward.png")
    return names


def _pct(o: dict[str, float]) -> str:
    return f"{o['rate']:.1%} [{o['ci95_low']:.1%}, {o['ci95_high']:.1%}]"


def _markdown(summary: dict[str, Any], figures: list[str], wall: float | None) -> str:
    lines = ["# fedsim report", ""]
    if wall is not None:
        lines += [f"Total wall time: {wall:.1f} s.", ""]
    lines += [
        "## Table 1: variance of normalised evaluation rewards",
        "",
        "The paper reports 0.0887, 0.0781 and 0.0429 for 1, 2 and 3 agents. Rewards are "
        "min-max normalised over all configurations here "
        f"(min {summary['normalisation']['min']:.3f}, max {summary['normalisation']['max']:.3f}).",
        "",
        "| configuration | agents | federated | mean reward | mean steps | variance |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in summary["configurations"].items():
        lines.append(
            f"| {name} | {c['agents']} | {c['strategy'] or 'no (local)'} | "
            f"{c['mean_reward']:.3f} | {c['mean_steps']:.1f} | "
            f"{c['normalised_reward_variance']:.4f} |"
        )
    lines += [
        "",
        "## Outcomes of the greedy evaluation (95% Wilson intervals over episodes)",
        "",
        "| configuration | episodes | success (goal) | collision | timeout |",
        "|---|---|---|---|---|",
    ]
    for name, c in summary["configurations"].items():
        o = c["outcomes"]
        lines.append(
            f"| {name} | {c['eval_episodes']} | {_pct(o['goal'])} | {_pct(o['collision'])} | "
            f"{_pct(o['timeout'])} |"
        )
    extra = [
        (name, agent, layout, rates)
        for name, c in summary["configurations"].items()
        for agent, a in c["per_agent"].items()
        for layout, rates in a["extra_evals"].items()
    ]
    if extra:
        lines += [
            "",
            "## Evaluation on other layouts",
            "",
            "| configuration | agent | layout | success | collision | timeout |",
            "|---|---|---|---|---|---|",
        ]
        for name, agent, layout, o in extra:
            lines.append(
                f"| {name} | {agent} | {layout} | {_pct(o['goal'])} | "
                f"{_pct(o['collision'])} | {_pct(o['timeout'])} |"
            )
    lines += ["", "## Figures", ""]
    lines += [f"![{f}](figures/{f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_report(root: Path) -> dict[str, Any]:
    """Write ``summary.json``, ``report.md`` and ``figures/`` under ``root``; return the summary."""
    configs = discover(root)
    summary = summarize(configs)
    wall_file = root / "wall_time.json"
    wall = json.loads(wall_file.read_text())["seconds"] if wall_file.exists() else None
    summary["wall_seconds"] = wall
    figures = _figures(configs, root / "figures", summary["normalisation"])
    (root / "summary.json").write_text(json.dumps(summary, indent=2))
    (root / "report.md").write_text(_markdown(summary, figures, wall))
    return summary
