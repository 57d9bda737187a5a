"""Tasks on top of any robot bridge; registers ``fedrl/Navigation-v0`` with Gymnasium.

``gymnasium.make("fedrl/Navigation-v0")`` builds :class:`NavigationEnv` with the paper's
defaults on the PyBullet bridge; keyword arguments are passed on (``config=``,
``bridge_options=``, ``render_mode=``). Registration is by entry-point string, so importing this
package imports neither pybullet nor the environment's module.
"""

import gymnasium

from fedclient.task.navigation import NavigationConfig, NavigationEnv

NAVIGATION_ID = "fedrl/Navigation-v0"

if NAVIGATION_ID not in gymnasium.registry:
    gymnasium.register(id=NAVIGATION_ID, entry_point="fedclient.task.navigation:NavigationEnv")

__all__ = ["NAVIGATION_ID", "NavigationConfig", "NavigationEnv"]
