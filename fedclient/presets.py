"""Per-environment starting points of ``fedclient train --env ID`` (``fedclient/presets.toml``).

A preset is a training budget (``steps`` or ``episodes``) and a ``[learner]`` section. An id
without one trains :data:`FALLBACK_LEARNER` with its defaults for :data:`FALLBACK_STEPS` steps,
which learns well on Discrete and Box tasks alike (the DDQN needs Discrete actions).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

FALLBACK_LEARNER = "ppo"
FALLBACK_STEPS = 100_000


@dataclass(frozen=True, kw_only=True)
class Preset:
    """How ``fedclient train --env`` trains one environment unless told otherwise."""

    steps: int | None = None
    episodes: int | None = None
    learner: dict[str, Any] = field(default_factory=lambda: {"type": FALLBACK_LEARNER})
    """The ``[learner]`` section: ``type`` and the learner's options."""


def presets() -> dict[str, Preset]:
    """Every shipped preset, by Gymnasium id."""
    text = resources.files("fedclient").joinpath("presets.toml").read_text()
    data = tomllib.loads(text)
    out = {}
    for env_id, table in data.items():
        learner = dict(table.get("learner", {}))
        learner.setdefault("type", FALLBACK_LEARNER)
        out[env_id] = Preset(steps=table.get("steps"), episodes=table.get("episodes"),
                             learner=learner)  # fmt: skip
    return out


def preset_for(env_id: str) -> Preset:
    """The preset of ``env_id``, or the fallback (PPO's defaults, 100,000 steps)."""
    return presets().get(env_id, Preset(steps=FALLBACK_STEPS))
