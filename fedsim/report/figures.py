"""The report's figures: one line, histogram or point per group (its agents and seeds averaged).

``training_curves.png`` (training return, moving average) and the paper's Figure 4 (evaluation
rewards, normalised, moving average), Figure 5 (their distribution with a normal fit) and
Figure 6 (mean steps against mean reward).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fedsim.report.summary import WINDOW, Config, by_group, moving_average

Groups = dict[str, list[Config]]
Norm = tuple[float, float]
"""``(min, span)`` of the normalisation."""


def _mean_curve(curves: Sequence[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
    """Mean of several curves, over the length they all have."""
    curves = [c for c in curves if c.size]
    if not curves:
        return np.array([], dtype=np.float64)
    n = min(c.size for c in curves)
    return np.asarray(np.mean([c[:n] for c in curves], axis=0), dtype=np.float64)


def _training_curves(ax: Any, groups: Groups, norm: Norm) -> None:
    for g, members in groups.items():
        curves = [moving_average(a.train_returns) for c in members for a in c.agents]
        ax.plot(_mean_curve(curves), label=f"{g} (mean of {len(curves)} agent runs)", lw=1.2)


def _eval_rewards(ax: Any, groups: Groups, norm: Norm) -> None:
    lo, span = norm
    for g, members in groups.items():
        curves = [
            moving_average((np.array([r["reward"] for r in a.eval_rows]) - lo) / span)
            for c in members
            for a in c.agents
        ]
        ax.plot(_mean_curve(curves), label=g, lw=1.2)


def _reward_distribution(ax: Any, groups: Groups, norm: Norm) -> None:
    lo, span = norm
    for i, (g, members) in enumerate(groups.items()):
        r = (np.concatenate([c.eval_rewards() for c in members]) - lo) / span
        if r.size:
            ax.hist(r, bins=20, range=(0, 1), alpha=0.4, density=True, label=g, color=f"C{i}")
            mu, sd = float(r.mean()), float(r.std()) or 1e-3
            xs = np.linspace(0, 1, 200)
            pdf = np.exp(-0.5 * ((xs - mu) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))
            ax.plot(xs, pdf, color=f"C{i}")


def _steps_vs_reward(ax: Any, groups: Groups, norm: Norm) -> None:
    for g, members in groups.items():
        rows = [r for c in members for r in c.rows]
        if rows:
            ax.scatter(
                np.mean([r["steps"] for r in rows]),
                np.mean([r["reward"] for r in rows]),
                s=60,
                label=g,
            )


_FIGURES: tuple[tuple[str, tuple[float, float], Callable[..., None], dict[str, str]], ...] = (
    ("training_curves.png", (8, 4.5), _training_curves, {
        "xlabel": "training episode",
        "ylabel": f"return ({WINDOW}-episode moving average)",
        "title": "Training reward curves",
    }),
    ("fig4_eval_rewards.png", (8, 4.5), _eval_rewards, {
        "xlabel": "evaluation episode",
        "ylabel": f"normalised reward ({WINDOW}-point moving average)",
        "title": "Figure 4: evaluation rewards",
    }),
    ("fig5_reward_distribution.png", (8, 4.5), _reward_distribution, {
        "xlabel": "normalised evaluation reward",
        "ylabel": "density",
        "title": "Figure 5: distribution of evaluation rewards (normal fit)",
    }),
    ("fig6_steps_vs_reward.png", (6, 4.5), _steps_vs_reward, {
        "xlabel": "mean steps per evaluation episode",
        "ylabel": "mean evaluation reward",
        "title": "Figure 6: mean steps vs mean reward",
    }),
)  # fmt: skip


def write_figures(configs: Sequence[Config], figdir: Path, norm: dict[str, float]) -> list[str]:
    """Draw every figure into ``figdir``; returns their file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figdir.mkdir(parents=True, exist_ok=True)
    groups = by_group(configs)
    lo_span = (norm["min"], (norm["max"] - norm["min"]) or 1.0)
    names = []
    for name, size, draw, labels in _FIGURES:
        fig, ax = plt.subplots(figsize=size)
        draw(ax, groups, lo_span)
        ax.set(**labels)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(figdir / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names
