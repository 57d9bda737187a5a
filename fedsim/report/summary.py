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
    wall_seconds: float | None = None
    """The run's wall time (its ``wall_time.json``), when it ran alone under its own fedsim."""

    @property
    def group(self) -> str:
        """Configurations repeated over seeds share a group."""
        return str(self.spec.get("group") or self.name)

    def eval_rewards(self) -> np.ndarray:
        return np.array([r["reward"] for a in self.agents for r in a.eval_rows], dtype=float)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def load_config(path: Path, name: str | None = None) -> Config:
    """The results of one fedsim configuration; ``name`` defaults to the spec's (or, for a
    plain ``fedsim run``, the directory's) name."""
    spec = json.loads((path / "fedsim.json").read_text())
    agents = []
    agents_root = path / "agents"  # missing when a run failed before any agent started
    for agent_dir in sorted(agents_root.iterdir()) if agents_root.is_dir() else []:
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
    if name is None:
        name = spec["name"] if spec["name"] != "." else path.name
    wall_file = path / "wall_time.json"
    wall = float(json.loads(wall_file.read_text())["seconds"]) if wall_file.exists() else None
    return Config(name=name, spec=spec, agents=agents, wall_seconds=wall)


def discover(root: Path) -> list[Config]:
    """The configurations under ``root`` (itself, or any directory below it)."""
    if (root / "fedsim.json").exists():
        return [load_config(root)]
    # named by their place under root: plain runs repeated over seeds share a directory name
    found = [
        load_config(p.parent, str(p.parent.relative_to(root)))
        for p in sorted(root.rglob("fedsim.json"))
    ]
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


_T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def mean_ci(values: Sequence[float], bounds: tuple[float, float] = (0.0, 1.0)) -> dict[str, float]:
    """Mean and 95% Student-t interval over independent runs (seeds), clipped to ``bounds``
    (a rate's interval never leaves [0, 1])."""
    x = np.asarray(values, dtype=float)
    mean = float(x.mean()) if x.size else 0.0
    if x.size < 2:
        return {"mean": mean, "ci95_low": mean, "ci95_high": mean, "n": float(x.size)}
    half = _T95.get(x.size - 1, 1.96) * float(x.std(ddof=1)) / math.sqrt(x.size)
    low, high = max(bounds[0], mean - half), min(bounds[1], mean + half)
    return {"mean": mean, "ci95_low": low, "ci95_high": high, "n": float(x.size)}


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
        if c.wall_seconds is not None:
            entry["wall_seconds"] = c.wall_seconds
        result["configurations"][c.name] = entry
    result["groups"] = _groups(configs, lo, span)
    return result


def _groups(configs: Sequence[Config], lo: float, span: float) -> dict[str, Any]:
    """Each group's evaluation pooled over its seeds, plus success over seeds (mean, t-CI)."""
    groups = _by_group(configs)
    out: dict[str, Any] = {}
    for name, members in groups.items():
        rows = [r for c in members for a in c.agents for r in a.eval_rows]
        rewards = np.array([r["reward"] for r in rows], dtype=float)
        per_seed = [
            float(np.mean([r["outcome"] == "goal" for a in c.agents for r in a.eval_rows]))
            for c in members
            if any(a.eval_rows for a in c.agents)
        ]
        first = members[0].spec
        layouts = sorted({k for c in members for a in c.agents for k in a.extra_evals})
        walls = [c.wall_seconds for c in members if c.wall_seconds is not None]
        out[name] = {
            "agents": len(members[0].agents),
            "federated": first.get("federated", True),
            "strategy": first.get("strategy") if first.get("federated", True) else None,
            "seeds": len(members),
            "eval_episodes": len(rows),
            "mean_reward": float(rewards.mean()) if rewards.size else 0.0,
            "mean_steps": float(np.mean([r["steps"] for r in rows])) if rows else 0.0,
            "normalised_reward_variance": float(np.var((rewards - lo) / span))
            if rewards.size
            else 0.0,
            "outcomes": outcome_rates(rows),
            "success_over_seeds": {**mean_ci(per_seed), "per_seed": per_seed},
            "extra_evals": {
                layout: _pooled([a.extra_evals.get(layout, []) for c in members for a in c.agents])
                for layout in layouts
            },
        }
        if len(walls) == len(members):
            out[name]["wall_seconds"] = {"mean": float(np.mean(walls)), "per_seed": walls}
    return out


def _pooled(row_lists: Sequence[Sequence[dict[str, Any]]]) -> dict[str, Any]:
    rows = [r for rows in row_lists for r in rows]
    return {"episodes": len(rows), "outcomes": outcome_rates(rows)}


def _by_group(configs: Sequence[Config]) -> dict[str, list[Config]]:
    groups: dict[str, list[Config]] = {}
    for c in configs:
        groups.setdefault(c.group, []).append(c)
    return groups


def _mean_curve(curves: Sequence[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
    """Mean of several curves, over the length they all have."""
    curves = [c for c in curves if c.size]
    if not curves:
        return np.array([], dtype=np.float64)
    n = min(c.size for c in curves)
    return np.asarray(np.mean([c[:n] for c in curves], axis=0), dtype=np.float64)


def _figures(configs: Sequence[Config], figdir: Path, norm: dict[str, float]) -> list[str]:
    """One line / histogram / point per group (averaged over its agents and seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir.mkdir(parents=True, exist_ok=True)
    lo, span = norm["min"], (norm["max"] - norm["min"]) or 1.0
    groups = _by_group(configs)
    names = []

    def save(fig: Any, ax: Any, name: str, **labels: str) -> None:
        ax.set(**labels)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(figdir / name, dpi=110)
        plt.close(fig)
        names.append(name)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for g, members in groups.items():
        curves = [moving_average(a.train_returns) for c in members for a in c.agents]
        ax.plot(_mean_curve(curves), label=f"{g} (mean of {len(curves)} agent runs)", lw=1.2)
    save(
        fig,
        ax,
        "training_curves.png",
        xlabel="training episode",
        ylabel=f"return ({WINDOW}-episode moving average)",
        title="Training reward curves",
    )

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for g, members in groups.items():
        curves = [
            moving_average((np.array([r["reward"] for r in a.eval_rows]) - lo) / span)
            for c in members
            for a in c.agents
        ]
        ax.plot(_mean_curve(curves), label=g, lw=1.2)
    save(
        fig,
        ax,
        "fig4_eval_rewards.png",
        xlabel="evaluation episode",
        ylabel=f"normalised reward ({WINDOW}-point moving average)",
        title="Figure 4: evaluation rewards",
    )

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for i, (g, members) in enumerate(groups.items()):
        r = (np.concatenate([c.eval_rewards() for c in members]) - lo) / span
        if r.size:
            ax.hist(r, bins=20, range=(0, 1), alpha=0.4, density=True, label=g, color=f"C{i}")
            mu, sd = float(r.mean()), float(r.std()) or 1e-3
            xs = np.linspace(0, 1, 200)
            pdf = np.exp(-0.5 * ((xs - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))
            ax.plot(xs, pdf, color=f"C{i}")
    save(
        fig,
        ax,
        "fig5_reward_distribution.png",
        xlabel="normalised evaluation reward",
        ylabel="density",
        title="Figure 5: distribution of evaluation rewards (normal fit)",
    )

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for g, members in groups.items():
        rows = [r for c in members for a in c.agents for r in a.eval_rows]
        if rows:
            ax.scatter(
                np.mean([r["steps"] for r in rows]),
                np.mean([r["reward"] for r in rows]),
                s=60,
                label=g,
            )
    save(
        fig,
        ax,
        "fig6_steps_vs_reward.png",
        xlabel="mean steps per evaluation episode",
        ylabel="mean evaluation reward",
        title="Figure 6: mean steps vs mean reward",
    )
    return names


def _pct(o: dict[str, float]) -> str:
    return f"{o['rate']:.1%} [{o['ci95_low']:.1%}, {o['ci95_high']:.1%}]"


def _markdown(summary: dict[str, Any], figures: list[str], wall: float | None) -> str:
    groups = summary["groups"]
    norm = summary["normalisation"]
    lines = ["# fedsim report", ""]
    if wall is not None:
        lines += [f"Total wall time: {wall:.1f} s.", ""]
    lines += [
        "## Table 1: variance of normalised evaluation rewards",
        "",
        "The paper reports 0.0887, 0.0781 and 0.0429 for 1, 2 and 3 agents. Rewards are "
        f"min-max normalised over every run here (min {norm['min']:.3f}, max {norm['max']:.3f}).",
        "",
        "| configuration | agents | federated | seeds | mean reward | mean steps | variance |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, g in groups.items():
        lines.append(
            f"| {name} | {g['agents']} | {g['strategy'] or 'no (local)'} | {g['seeds']} | "
            f"{g['mean_reward']:.3f} | {g['mean_steps']:.1f} | "
            f"{g['normalised_reward_variance']:.4f} |"
        )
    lines += [
        "",
        "## Outcomes of the greedy evaluation",
        "",
        "Rates pooled over every agent and seed, with 95% Wilson intervals over episodes; the "
        "last column is the success rate's mean over seeds with a 95% Student-t interval.",
        "",
        "| configuration | episodes | success (goal) | collision | timeout | success over seeds |",
        "|---|---|---|---|---|---|",
    ]
    for name, g in groups.items():
        o, s = g["outcomes"], g["success_over_seeds"]
        over = (
            f"{s['mean']:.1%} [{s['ci95_low']:.1%}, {s['ci95_high']:.1%}] (n={s['n']:.0f}: "
            + ", ".join(f"{v:.1%}" for v in s["per_seed"])
            + ")"
            if s["n"] > 1
            else "one seed"
        )
        lines.append(
            f"| {name} | {g['eval_episodes']} | {_pct(o['goal'])} | {_pct(o['collision'])} | "
            f"{_pct(o['timeout'])} | {over} |"
        )
    timed = {n: g["wall_seconds"] for n, g in groups.items() if "wall_seconds" in g}
    if timed:
        lines += [
            "",
            "## Wall time",
            "",
            "Each run's whole fedsim wall time (start-up, training, evaluation), mean over seeds.",
            "",
            "| configuration | seeds | mean wall time | per seed |",
            "|---|---|---|---|",
        ]
        for name, w in timed.items():
            per = ", ".join(f"{v:.0f} s" for v in w["per_seed"])
            lines.append(f"| {name} | {len(w['per_seed'])} | {w['mean']:.1f} s | {per} |")
    pooled = [
        (name, layout, e["episodes"], e["outcomes"])
        for name, g in groups.items()
        for layout, e in g["extra_evals"].items()
    ]
    if pooled:
        lines += [
            "",
            "## Evaluation on other layouts, pooled over agents and seeds",
            "",
            "| configuration | layout | episodes | success | collision | timeout |",
            "|---|---|---|---|---|---|",
        ]
        for name, layout, n, o in pooled:
            lines.append(
                f"| {name} | {layout} | {n} | {_pct(o['goal'])} | "
                f"{_pct(o['collision'])} | {_pct(o['timeout'])} |"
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
    if not any(a.eval_rows for c in configs for a in c.agents):
        raise ValueError(f"{root}: no evaluation logs (agents/*/eval.jsonl) to report on")
    summary = summarize(configs)
    wall_file = root / "wall_time.json"
    wall = json.loads(wall_file.read_text())["seconds"] if wall_file.exists() else None
    summary["wall_seconds"] = wall
    figures = _figures(configs, root / "figures", summary["normalisation"])
    (root / "summary.json").write_text(json.dumps(summary, indent=2))
    (root / "report.md").write_text(_markdown(summary, figures, wall))
    return summary
