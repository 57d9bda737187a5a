"""``fedsim``: a tool on top of both sides, a whole fleet on one machine.

It starts a ``fedserver`` and N robots as processes on loopback, runs experiments the robot
package knows nothing of (Byzantine robots, stragglers: hooks installed by its own robot entry
point, ``python -m fedsim.robot``) and writes reports. Modules: ``cli`` (the ``fedsim``
command), ``specs`` (what a run is, and each robot's files), ``launch`` (the processes),
``hooks`` (attacks and delays), ``robot`` (the robot entry point) and ``report`` (summary,
figures, Markdown).
"""
