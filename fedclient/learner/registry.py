"""Choosing a learner by name: built-in import strings, extended by the ``fedrl.learners`` group.

``[learner] type = "ddqn"`` (the default) picks the learner; the other keys of ``[learner]``
are its options (its ``Config`` dataclass). A name maps to an import string
``"package.module:ClassName"``, imported only when chosen. Another package adds a learner by
declaring an entry point::

    [project.entry-points."fedrl.learners"]
    sac = "my_sac:SACLearner"

Built-in names take precedence over entry points of the same name (as for bridges).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
from collections.abc import Mapping
from typing import Any, cast

import gymnasium as gym

from fedclient.learner.base import Learner, LearnerType
from fedrl.options import build_options

ENTRY_POINT_GROUP = "fedrl.learners"
DEFAULT_LEARNER = "ddqn"

_BUILTIN: dict[str, str] = {
    "ddqn": "fedclient.learner.ddqn:DQNLearner",
    "ppo": "fedclient.learner.ppo:PPOLearner",
}


def registered_learners() -> dict[str, str]:
    """Every registered learner name and its import string (built-ins first)."""
    entries = {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}
    return {**_BUILTIN, **{k: v for k, v in sorted(entries.items()) if k not in _BUILTIN}}


def learner_class(name: str) -> LearnerType:
    """The learner class registered as ``name``, importing its module now.

    Raises ``ValueError`` for an unknown name, a module that does not import, or a target that
    is not a learner class (no ``Config`` dataclass, or not callable).
    """
    targets = registered_learners()
    target = targets.get(name)
    if target is None:
        raise ValueError(
            f"unknown learner {name!r}; registered learners: {', '.join(targets)} (others can "
            f"be added through the {ENTRY_POINT_GROUP!r} entry-point group)"
        )
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"learner {name!r} ({target}) cannot be imported: {exc}") from exc
    cls = getattr(module, attr, None)
    config = getattr(cls, "Config", None)
    if not callable(cls) or not (isinstance(config, type) and dataclasses.is_dataclass(config)):
        raise ValueError(
            f"learner {name!r}: {target!r} is not a learner class (it needs a Config dataclass "
            "and a constructor (observation_space, action_space, config))"
        )
    return cast(LearnerType, cls)


def learner_config(name: str, options: Mapping[str, object], *, owner: str | None = None) -> Any:
    """The options of learner ``name`` (a ``[learner]`` section without ``type``), validated;
    a ``ValueError`` starting with ``owner`` names the key of an unknown or invalid one."""
    owner = owner or f"learner {name!r}"
    try:
        cls = learner_class(name)
    except ValueError as exc:
        raise ValueError(f"{owner}: {exc}") from exc
    return build_options(cls.Config, options, owner=owner)


def make_learner(
    name: str, config: Any, observation_space: gym.Space[Any], action_space: gym.Space[Any]
) -> Learner:
    """A new learner ``name`` with ``config`` (from :func:`learner_config`) for these spaces."""
    learner = learner_class(name)(observation_space, action_space, config)
    if not isinstance(learner, Learner):
        raise ValueError(f"learner {name!r} does not implement the Learner protocol")
    return learner
