"""Where fedsim's robots run: a backend starts, watches and stops each robot's job.

``processes`` (the default) runs them as child processes of fedsim on this machine;
``ray`` as Ray actors placed anywhere on a cluster (``fedsim.backends.ray_cluster``; needs
``pip install 'fedrl[ray]'``). ``fedsim.backends.base`` says what a job is.
"""

from __future__ import annotations

from fedsim.backends.base import Backend, Command, Job, Started

BACKENDS = ("processes", "ray")

__all__ = ["BACKENDS", "Backend", "Command", "Job", "Started"]
