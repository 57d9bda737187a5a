"""An exported ONNX policy, run with onnxruntime alone: no torch, no learner.

:class:`OnnxPolicy` loads a file written by ``fedclient export --format onnx``, reads its
spaces from the file's metadata, checks them against the environment it is to drive and maps
one observation to one action. This module imports numpy, onnxruntime and the space helpers
only (``pip install 'fedrl[drive]'``), so a small robot computer without torch runs it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from fedclient.spaces import describe_space, same_space


class OnnxPolicy:
    """The greedy policy of an exported file: ``policy(obs) -> action``."""

    def __init__(self, path: Path) -> None:
        try:
            import onnxruntime
        except ImportError as exc:
            raise ValueError(
                f"running an ONNX policy needs onnxruntime ({exc}): pip install 'fedrl[drive]'"
            ) from exc
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1  # tiny MLPs: a second thread only costs
        options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(
                str(path), options, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ValueError(f"{path}: cannot load the ONNX policy: {exc}") from exc
        meta = self.session.get_modelmeta().custom_metadata_map
        try:
            self.metadata = {k.removeprefix("fedrl."): json.loads(v) for k, v in meta.items()
                             if k.startswith("fedrl.")}  # fmt: skip
            self.observation_space: dict[str, Any] = self.metadata["observation_space"]
            self.action_space: dict[str, Any] = self.metadata["action_space"]
        except (KeyError, ValueError) as exc:
            raise ValueError(
                f"{path}: not a fedrl policy (its metadata lacks {exc}); write it with "
                "fedclient export"
            ) from exc
        self.path = path
        self.discrete = self.action_space["type"] == "Discrete"
        self._size = int(np.prod(self.observation_space["shape"]))

    def check(self, env: gym.Env[Any, Any]) -> None:
        """``ValueError`` unless ``env``'s observation and action spaces are the policy's."""
        for what, mine, theirs in (
            ("observation", self.observation_space, env.observation_space),
            ("action", self.action_space, env.action_space),
        ):
            described = describe_space(theirs)
            if not same_space(mine, described):
                raise ValueError(
                    f"{self.path} was trained for the {what} space {_short(mine)}, but this "
                    f"robot's is {_short(described)}: check its [task] (actions, range_rays, "
                    "normalize_observations, speeds) against the one it was trained with"
                )

    def __call__(self, obs: npt.ArrayLike) -> Any:
        """The action for one observation (an int, or a float32 array within the box)."""
        x = np.asarray(obs, dtype=np.float32).reshape(1, self._size)
        action, _ = self.session.run(None, {"obs": x})
        return int(action[0]) if self.discrete else np.asarray(action[0], dtype=np.float32)

    def outputs(self, obs: npt.ArrayLike) -> tuple[npt.NDArray[Any], npt.NDArray[np.float32]]:
        """Both outputs (actions, values) for a batch of observations ``(B, obs_dim)``."""
        x = np.asarray(obs, dtype=np.float32).reshape(-1, self._size)
        action, values = self.session.run(None, {"obs": x})
        return np.asarray(action), np.asarray(values, dtype=np.float32)


def _short(space: dict[str, Any]) -> str:
    if space["type"] == "Discrete":
        return f"Discrete({space['n']})"
    return f"Box(shape={tuple(space['shape'])}, low={space['low']}, high={space['high']})"
