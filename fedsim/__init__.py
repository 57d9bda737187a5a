"""``fedsim``: a tool on top of both sides, a whole fleet on one machine (or a Ray cluster).

It starts a ``fedserver`` and N robots, as processes on loopback or as Ray actors on a
cluster, runs experiments the robot package knows nothing of (Byzantine robots, stragglers:
hooks installed by its own robot entry point, ``python -m fedsim.robot``) and writes reports.
Modules: ``cli`` (the ``fedsim`` command), ``specs`` (what a run is, and each robot's files),
``launch`` (a run's server and robot jobs), ``backends`` (where the jobs run: processes or
Ray actors), ``hooks`` (attacks and delays), ``robot`` (the robot entry point) and ``report``
(summary, figures, Markdown).
"""
