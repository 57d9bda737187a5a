"""Tasks on top of any robot bridge; registers ``fedrl/Navigation-v0`` with Gymnasium.

``gymnasium.make("fedrl/Navigation-v0")`` builds :class:`NavigationEnv` with the paper's
defaults on the PyBullet bridge, limited to :data:`MAX_EPISODE_STEPS` steps per episode
(``max_episode_steps=N`` changes that); keyword arguments are passed on (``config=``,
``bridge_options=``, ``render_mode=``). Importing this package imports no simulator: pybullet
is loaded only when a sim bridge is built. :class:`TimeLimit` is the episode limit that also
tells the task its episode ended (``fedclient.task.limit``).
"""

import gymnasium

from fedclient.task.limit import TimeLimit
from fedclient.task.navigation import NavigationConfig, NavigationEnv

NAVIGATION_ID = "fedrl/Navigation-v0"
MAX_EPISODE_STEPS = 200
"""The navigation task's episode limit unless configured (the paper's 200 steps)."""

if NAVIGATION_ID not in gymnasium.registry:
    gymnasium.register(
        id=NAVIGATION_ID,
        entry_point="fedclient.task.navigation:NavigationEnv",
        max_episode_steps=MAX_EPISODE_STEPS,
    )

__all__ = ["MAX_EPISODE_STEPS", "NAVIGATION_ID", "NavigationConfig", "NavigationEnv", "TimeLimit"]
