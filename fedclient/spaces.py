"""Gymnasium spaces as plain data, for model cards and policy files, and back.

``describe_space`` gives ``{"type": "Box", "shape", "low", "high", "dtype"}`` or
``{"type": "Discrete", "n", "start"}``; two spaces are the same for a policy when their
descriptions are equal (:func:`same_space`, bounds compared as float32). Only numpy and
gymnasium are imported: ``fedclient drive`` uses this without torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np


def describe_space(space: gym.Space[Any]) -> dict[str, Any]:
    """Plain JSON-ready data of a Box or Discrete space; ``ValueError`` for any other."""
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "low": np.asarray(space.low, dtype=np.float64).reshape(-1).tolist(),
            "high": np.asarray(space.high, dtype=np.float64).reshape(-1).tolist(),
            "dtype": str(space.dtype),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    raise ValueError(f"only Box and Discrete spaces can be described, got {space}")


def space_from(data: Mapping[str, Any]) -> gym.Space[Any]:
    """The space :func:`describe_space` described."""
    if data.get("type") == "Box":
        shape = tuple(int(n) for n in data["shape"])
        dtype = np.dtype(data["dtype"])
        low = np.asarray(data["low"], dtype=dtype).reshape(shape)
        high = np.asarray(data["high"], dtype=dtype).reshape(shape)
        return gym.spaces.Box(low, high, shape=shape, dtype=dtype)
    if data.get("type") == "Discrete":
        return gym.spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
    raise ValueError(f"unknown space description {dict(data)!r}")


def same_space(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether two descriptions are of the same space (bounds compared as float32)."""
    if a.get("type") != b.get("type"):
        return False
    if a["type"] == "Discrete":
        return bool(a["n"] == b["n"] and a.get("start", 0) == b.get("start", 0))
    bounds_equal = all(np.array_equal(np.float32(a[k]), np.float32(b[k])) for k in ("low", "high"))
    return bool(list(a["shape"]) == list(b["shape"]) and bounds_equal)
