"""``report.md``: the summary as Markdown tables (Table 1, outcomes, wall time, other layouts)."""

from __future__ import annotations

from typing import Any

Summary = dict[str, Any]


def _pct(o: dict[str, float]) -> str:
    return f"{o['rate']:.1%} [{o['ci95_low']:.1%}, {o['ci95_high']:.1%}]"


def _rates(o: dict[str, dict[str, float]]) -> str:
    return f"{_pct(o['goal'])} | {_pct(o['collision'])} | {_pct(o['timeout'])}"


def _table1(summary: Summary) -> list[str]:
    norm = summary["normalisation"]
    lines = [
        "## Table 1: variance of normalised evaluation rewards",
        "",
        "The paper reports 0.0887, 0.0781 and 0.0429 for 1, 2 and 3 agents. Rewards are "
        f"min-max normalised over every run here (min {norm['min']:.3f}, max {norm['max']:.3f}).",
        "",
        "| configuration | agents | federated | seeds | mean reward | mean steps | variance |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, g in summary["groups"].items():
        lines.append(
            f"| {name} | {g['agents']} | {g['strategy'] or 'no (local)'} | {g['seeds']} | "
            f"{g['mean_reward']:.3f} | {g['mean_steps']:.1f} | "
            f"{g['normalised_reward_variance']:.4f} |"
        )
    return lines


def _outcomes(summary: Summary) -> list[str]:
    lines = [
        "## Outcomes of the greedy evaluation",
        "",
        "Rates pooled over every agent and seed, with 95% Wilson intervals over episodes; the "
        "last column is the success rate's mean over seeds with a 95% Student-t interval.",
        "",
        "| configuration | episodes | success (goal) | collision | timeout | success over seeds |",
        "|---|---|---|---|---|---|",
    ]
    for name, g in summary["groups"].items():
        s = g["success_over_seeds"]
        over = (
            f"{s['mean']:.1%} [{s['ci95_low']:.1%}, {s['ci95_high']:.1%}] (n={s['n']:.0f}: "
            + ", ".join(f"{v:.1%}" for v in s["per_seed"])
            + ")"
            if s["n"] > 1
            else "one seed"
        )
        lines.append(f"| {name} | {g['eval_episodes']} | {_rates(g['outcomes'])} | {over} |")
    return lines


def _table(title: str, columns: str, rows: list[str], note: str = "") -> list[str]:
    """A titled Markdown table (nothing at all without rows)."""
    if not rows:
        return []
    head = [f"## {title}", ""] + ([note, ""] if note else [])
    bar = "|" + "---|" * (columns.count("|") + 1)
    return [*head, f"| {columns} |", bar, *rows]


def _wall_times(summary: Summary) -> list[str]:
    rows = [
        f"| {name} | {len(w['per_seed'])} | {w['mean']:.1f} s | "
        + ", ".join(f"{v:.0f} s" for v in w["per_seed"])
        + " |"
        for name, w in ((n, g.get("wall_seconds")) for n, g in summary["groups"].items())
        if w is not None
    ]
    return _table(
        "Wall time",
        "configuration | seeds | mean wall time | per seed",
        rows,
        "Each run's whole fedsim wall time (start-up, training, evaluation), mean over seeds.",
    )


def _other_layouts_pooled(summary: Summary) -> list[str]:
    rows = [
        f"| {name} | {layout} | {e['episodes']} | {_rates(e['outcomes'])} |"
        for name, g in summary["groups"].items()
        for layout, e in g["extra_evals"].items()
    ]
    return _table(
        "Evaluation on other layouts, pooled over agents and seeds",
        "configuration | layout | episodes | success | collision | timeout",
        rows,
    )


def _other_layouts(summary: Summary) -> list[str]:
    rows = [
        f"| {name} | {agent} | {layout} | {_rates(rates)} |"
        for name, c in summary["configurations"].items()
        for agent, a in c["per_agent"].items()
        for layout, rates in a["extra_evals"].items()
    ]
    return _table(
        "Evaluation on other layouts",
        "configuration | agent | layout | success | collision | timeout",
        rows,
    )


def markdown(summary: Summary, figures: list[str], wall: float | None) -> str:
    """``report.md`` from ``summary.json``'s content, linking ``figures``."""
    lines = ["# fedsim report", ""]
    if wall is not None:
        lines += [f"Total wall time: {wall:.1f} s.", ""]
    for section in (_table1, _outcomes, _wall_times, _other_layouts_pooled, _other_layouts):
        part = section(summary)
        if part:
            lines += [*part, ""]
    lines += ["## Figures", ""]
    lines += [f"![{f}](figures/{f})" for f in figures]
    return "\n".join(lines) + "\n"
