"""Models on disk: named float32 arrays in an ``.npz`` (read with ``allow_pickle=False``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fedclient.learner.base import Weights
from fedrl.files import write_atomic


def save_model(path: Path, weights: Mapping[str, npt.NDArray[Any]]) -> None:
    """Write named arrays as ``.npz`` atomically and durably (temp file, fsync, rename): a
    checkpoint may name the file, so it must never be older than the checkpoint."""
    write_atomic(path, lambda f: np.savez(f, **weights))  # type: ignore[arg-type]


def load_model(path: Path) -> Weights:
    """The named float32 arrays of a ``.npz``; ``ValueError`` naming the file if unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: np.asarray(data[name], dtype=np.float32) for name in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read model: {exc}") from exc


def as_weights(arrays: Mapping[str, npt.NDArray[Any]]) -> Weights:
    """Named float32 arrays (what learners take) from any received mapping."""
    return {name: np.asarray(a, dtype=np.float32) for name, a in arrays.items()}
