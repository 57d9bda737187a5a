"""Where fedsim's robots run: a backend starts, watches and stops each robot's job.

``processes`` (the default) runs them as child processes of fedsim on this machine
(``fedsim.backends.processes``); ``ray`` as Ray actors placed anywhere on a cluster
(``fedsim.backends.ray_cluster``, which needs ``pip install 'fedrl[ray]'``).
``fedsim.backends.base`` says what a job is and what a backend does with it.
"""

from __future__ import annotations

from dataclasses import dataclass

from fedsim.backends.base import Backend, Command, Job, Started

BACKENDS = ("processes", "ray")


@dataclass(frozen=True, kw_only=True)
class RayOptions:
    """The ``fedsim --backend ray`` options."""

    address: str | None = None
    """The cluster (``HOST:PORT`` of its head, or ``auto``); None: a local instance."""
    robot_cpus: float = 1.0
    """CPUs each robot's actor reserves (a ``ros2`` robot's stand-in included)."""
    restarts: int = 1
    """How often a robot whose actor died is started again."""
    server_host: str | None = None
    """The address robots reach the server at (default: this node's address in the cluster)."""

    def __post_init__(self) -> None:
        if not self.robot_cpus > 0:
            raise ValueError(f"--robot-cpus must be > 0, got {self.robot_cpus}")
        if self.restarts < 0:
            raise ValueError(f"--robot-restarts must be >= 0, got {self.restarts}")
        if self.address is not None and self.address.startswith("ray://"):
            raise ValueError(
                "--ray-address: fedsim runs the federation server where it runs, so it must "
                "run on a node of the cluster: give the head's HOST:PORT, not a ray:// "
                "(Ray Client) address"
            )


def open_backend(name: str, ray: RayOptions | None = None, robots: int = 1) -> Backend:
    """The backend ``name``; ``ray`` needs the Ray options and the most robots a batch runs
    at a time (a local instance is sized for them). ``close()`` it when done."""
    if name == "processes":
        from fedsim.backends.processes import ProcessBackend

        return ProcessBackend()
    if name != "ray":
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    try:
        from fedsim.backends.ray_cluster import RayBackend
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise ValueError("--backend ray needs Ray: pip install 'fedrl[ray]'") from None
    return RayBackend(ray or RayOptions(), robots)


__all__ = ["BACKENDS", "Backend", "Command", "Job", "RayOptions", "Started", "open_backend"]
