"""Choosing a bridge by name: built-in import strings, extended by the ``fedrl.bridges`` group.

A name maps to an import string ``"package.module:ClassName"``; the module is imported only when
that bridge is chosen, so pybullet, rclpy and python-can stay optional. Another package adds a
bridge by declaring an entry point::

    [project.entry-points."fedrl.bridges"]
    mybase = "mybase_bridge:MyBaseBridge"

Built-in names take precedence over entry points of the same name.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass

from bridges.base import BridgeError, BridgeUnavailableError, RobotBridge

ENTRY_POINT_GROUP = "fedrl.bridges"


@dataclass(frozen=True, kw_only=True)
class _Entry:
    target: str
    """Import string ``module:ClassName``."""
    extra: str | None = None
    """The fedrl extra that installs what the bridge needs."""
    requires: tuple[str, ...] = ()
    """Top-level modules the backend imports (checked by :func:`available_bridges`)."""
    origin: str = "fedrl"
    """Who registered it (a distribution name for entry points)."""


_BUILTIN: dict[str, _Entry] = {
    "sim": _Entry(target="bridges.sim:PyBulletBridge", extra="sim", requires=("pybullet",)),
    "ros2": _Entry(target="bridges.ros2:Ros2Bridge", extra="ros2", requires=("rclpy",)),
    "can": _Entry(target="bridges.real_robot:CanBridge", extra="can", requires=("can", "cantools")),
}


def _entries() -> dict[str, _Entry]:
    entries: dict[str, _Entry] = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        origin = ep.dist.name if ep.dist is not None else "an installed package"
        entries.setdefault(ep.name, _Entry(target=ep.value, origin=origin))
    entries.update(_BUILTIN)
    return entries


def registered_bridges() -> dict[str, str]:
    """Every registered bridge name and its import string, installed or not."""
    return {name: entry.target for name, entry in sorted(_entries().items())}


def available_bridges() -> list[str]:
    """Names of the registered bridges whose module and dependencies are installed.

    Looks modules up without importing them (a backend is imported only when chosen).
    """
    names = []
    for name, entry in sorted(_entries().items()):
        module = entry.target.partition(":")[0]
        if all(_findable(m) for m in (module, *entry.requires)):
            names.append(name)
    return names


def _findable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def bridge_class(name: str) -> type[RobotBridge]:
    """The bridge class registered as ``name``, importing its module now.

    Raises :class:`BridgeUnavailableError` for an unknown name, a bridge this version does not
    ship, or a missing optional dependency (the message names the extra to install).
    """
    entries = _entries()
    entry = entries.get(name)
    if entry is None:
        raise BridgeUnavailableError(
            f"unknown bridge {name!r}; registered bridges: {', '.join(sorted(entries))} "
            f"(others can be added through the {ENTRY_POINT_GROUP!r} entry-point group)"
        )
    module_name, _, attr = entry.target.partition(":")
    install = f"pip install 'fedrl[{entry.extra}]'" if entry.extra else f"reinstall {entry.origin}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if missing and (module_name == missing or module_name.startswith(missing + ".")):
            raise BridgeUnavailableError(
                f"bridge {name!r} is not available in this version of {entry.origin} "
                f"(module {module_name!r} is not installed); once it is, it needs "
                f"the extra: {install}"
            ) from exc
        raise BridgeUnavailableError(
            f"bridge {name!r} needs the package {missing!r}, which is not installed: {install}"
        ) from exc
    except ImportError as exc:
        raise BridgeUnavailableError(
            f"bridge {name!r} could not be imported ({exc}); check its dependencies: {install}"
        ) from exc
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, RobotBridge)):
        raise BridgeError(
            f"bridge {name!r}: {entry.target!r} (registered by {entry.origin}) "
            "is not a RobotBridge subclass"
        )
    return cls


def make_bridge(name: str, **options: object) -> RobotBridge:
    """Build the bridge registered as ``name`` with its options (a ``[bridge]`` TOML section).

    Unknown or invalid options are a ``ValueError`` naming the key.
    """
    cls: Callable[..., RobotBridge] = bridge_class(name)
    return cls(**options)
