"""The numbers of a fedsim report: results loaded from disk and ``summary.json``.

A results directory holds one configuration (``fedsim.json`` at its top) or several (one per
subdirectory, as ``fedsim paper`` writes). Per configuration and per group of configurations
that differ only by seed: mean reward and steps, the variance of normalised evaluation rewards
(the paper's Table 1), and success, collision and timeout rates with 95% Wilson confidence
intervals over the evaluation episodes of all agents; per group also the success rate's mean
over seeds with a Student-t interval.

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

from fedrl.outcomes import OUTCOMES, rate, succeeded

WINDOW = 20
"""Points of the moving averages in the figures."""

Row = dict[str, Any]


@dataclass
class Agent:
    name: str
    train_returns: list[float]
    eval_rows: list[Row]
    extra_evals: dict[str, list[Row]] = field(default_factory=dict)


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

    @property
    def rows(self) -> list[Row]:
        """The evaluation episodes of all its agents."""
        return [r for a in self.agents for r in a.eval_rows]

    def eval_rewards(self) -> np.ndarray:
        return np.array([r["reward"] for r in self.rows], dtype=float)


def _jsonl(path: Path) -> list[Row]:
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


def outcome_rates(rows: Sequence[Row]) -> dict[str, dict[str, float]]:
    """Each outcome's rate over ``rows`` with its 95% Wilson interval."""
    n = len(rows)
    out = {}
    for outcome in OUTCOMES:
        k = sum(r["outcome"] == outcome for r in rows)
        lo, hi = wilson(k, n)
        out[outcome] = {"rate": k / n if n else 0.0, "ci95_low": lo, "ci95_high": hi}
    return out


def success_rate(rows: Sequence[Row]) -> float:
    """Fraction of evaluation ``rows`` that reached the goal (``fedrl.outcomes``)."""
    return rate(succeeded(r["outcome"]) for r in rows)


def _kind(spec: dict[str, Any]) -> dict[str, Any]:
    federated = spec.get("federated", True)
    return {"federated": federated, "strategy": spec.get("strategy") if federated else None}


def _metrics(rows: Sequence[Row], lo: float, span: float) -> dict[str, Any]:
    """The figures of a set of evaluation episodes (one configuration's, or a group's)."""
    rewards = np.array([r["reward"] for r in rows], dtype=float)
    return {
        "eval_episodes": len(rows),
        "mean_reward": float(rewards.mean()) if rewards.size else 0.0,
        "mean_steps": float(np.mean([r["steps"] for r in rows])) if rows else 0.0,
        "normalised_reward_variance": float(np.var((rewards - lo) / span)) if rewards.size else 0.0,
        "outcomes": outcome_rates(rows),
    }


def _per_agent(a: Agent) -> dict[str, Any]:
    rows = a.eval_rows
    return {
        "mean_reward": float(np.mean([r["reward"] for r in rows])) if rows else 0.0,
        "mean_steps": float(np.mean([r["steps"] for r in rows])) if rows else 0.0,
        "success_rate": success_rate(rows),
        "train_episodes": len(a.train_returns),
        "extra_evals": {layout: outcome_rates(extra) for layout, extra in a.extra_evals.items()},
    }


def summarize(configs: Sequence[Config]) -> dict[str, Any]:
    """``summary.json``: the normalisation, every configuration and every group."""
    pooled = np.concatenate([c.eval_rewards() for c in configs]) if configs else np.array([])
    lo, hi = (float(pooled.min()), float(pooled.max())) if pooled.size else (0.0, 1.0)
    span = hi - lo or 1.0
    result: dict[str, Any] = {"normalisation": {"min": lo, "max": hi}, "configurations": {}}
    for c in configs:
        entry: dict[str, Any] = {
            "agents": len(c.agents),
            **_kind(c.spec),
            **_metrics(c.rows, lo, span),
            "per_agent": {a.name: _per_agent(a) for a in c.agents},
        }
        if c.wall_seconds is not None:
            entry["wall_seconds"] = c.wall_seconds
        result["configurations"][c.name] = entry
    result["groups"] = _groups(configs, lo, span)
    return result


def by_group(configs: Sequence[Config]) -> dict[str, list[Config]]:
    """The configurations of each group, in order of appearance."""
    groups: dict[str, list[Config]] = {}
    for c in configs:
        groups.setdefault(c.group, []).append(c)
    return groups


def _groups(configs: Sequence[Config], lo: float, span: float) -> dict[str, Any]:
    """Each group's evaluation pooled over its seeds, plus success over seeds (mean, t-CI)."""
    out: dict[str, Any] = {}
    for name, members in by_group(configs).items():
        per_seed = [success_rate(c.rows) for c in members if c.rows]
        layouts = sorted({k for c in members for a in c.agents for k in a.extra_evals})
        walls = [c.wall_seconds for c in members if c.wall_seconds is not None]
        out[name] = {
            "agents": len(members[0].agents),
            **_kind(members[0].spec),
            "seeds": len(members),
            **_metrics([r for c in members for r in c.rows], lo, span),
            "success_over_seeds": {**mean_ci(per_seed), "per_seed": per_seed},
            "extra_evals": {
                layout: _pooled([a.extra_evals.get(layout, []) for c in members for a in c.agents])
                for layout in layouts
            },
        }
        if len(walls) == len(members):
            out[name]["wall_seconds"] = {"mean": float(np.mean(walls)), "per_seed": walls}
    return out


def _pooled(row_lists: Sequence[Sequence[Row]]) -> dict[str, Any]:
    rows = [r for rows in row_lists for r in rows]
    return {"episodes": len(rows), "outcomes": outcome_rates(rows)}
