"""The report of a fedsim results directory: ``summary.json``, ``report.md``, ``figures/``.

For each configuration the report shows what the paper shows (Figure 4: evaluation rewards,
normalised, 20-episode moving average; Figure 5: the distribution of evaluation rewards;
Figure 6: mean steps vs mean reward; Table 1: the variance of normalised evaluation rewards) and
what it does not: success, collision and timeout rates with 95% confidence intervals.
``summary`` computes the numbers, ``figures`` draws, ``markdown`` writes the tables.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fedsim.report.figures import write_figures
from fedsim.report.markdown import markdown
from fedsim.report.summary import discover, mean_ci, moving_average, summarize, wilson

__all__ = ["discover", "mean_ci", "moving_average", "summarize", "wilson", "write_report"]


def write_report(root: Path) -> dict[str, Any]:
    """Write ``summary.json``, ``report.md`` and ``figures/`` under ``root``; return the summary."""
    configs = discover(root)
    if not any(a.eval_rows for c in configs for a in c.agents):
        raise ValueError(f"{root}: no evaluation logs (agents/*/eval.jsonl) to report on")
    summary = summarize(configs)
    wall_file = root / "wall_time.json"
    wall = json.loads(wall_file.read_text())["seconds"] if wall_file.exists() else None
    summary["wall_seconds"] = wall
    figures = write_figures(configs, root / "figures", summary["normalisation"])
    (root / "summary.json").write_text(json.dumps(summary, indent=2))
    (root / "report.md").write_text(markdown(summary, figures, wall))
    return summary
