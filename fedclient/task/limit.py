"""The episode limit: Gymnasium's ``TimeLimit``, which also tells the environment.

Episode length is capped in one place, a ``TimeLimit`` wrapper around the environment
(Gymnasium's convention: after ``max_episode_steps`` steps the episode is *truncated*, not
terminated, so learners still bootstrap through it). The learners and loops never cap episodes.

Gymnasium's wrapper decides after the environment's step has returned, so on its own the
environment would not know its episode ended: a robot's base would keep its last command until
the next ``reset``. This :class:`TimeLimit` therefore calls ``truncate()`` on the unwrapped
environment when it cuts an episode, if the environment has that method, and merges the info
entries it returns (the navigation task ends the episode there, halts the base and reports
``outcome = "timeout"``). ``fedclient`` builds the navigation task with it (``make_env``);
``gymnasium.make("fedrl/Navigation-v0")`` applies Gymnasium's own ``TimeLimit``, which does not
call ``truncate()`` (harmless in simulation; wrap a real base with this one).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym


class TimeLimit(gym.wrappers.TimeLimit[Any, Any]):
    """Truncate after ``max_episode_steps`` steps and tell the environment (see the module)."""

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        if truncated and not terminated:
            truncate = getattr(self.env.unwrapped, "truncate", None)
            if callable(truncate):
                info = {**info, **truncate()}
        return obs, reward, terminated, truncated, info
