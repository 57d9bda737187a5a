"""An exported ONNX policy, run with onnxruntime alone: no torch, no learner.

:class:`OnnxPolicy` loads a file written by ``fedclient export --format onnx``, reads its
spaces from the file's metadata, checks them against the environment it is to drive and maps
one observation to one action. This module imports numpy, onnxruntime and the space helpers
only (``pip install 'fedrl[drive]'``), so a small robot computer without torch runs it.

Loading checks the graph itself, before anything is given a bridge: it must take exactly one
float32 input ``obs`` of shape ``(batch, obs_dim)`` with the metadata's ``obs_dim``, give the
outputs ``action`` (int64 for Discrete actions, float32 for Box) and ``values`` (read by
name, in any order), and on :mod:`fedclient.model_check`'s probe observations drawn from the
metadata's observation space give finite values and actions within the action space. A
policy with NaN values (argmax then picks action 0, "forward", on every step) or a graph that
does not fit its metadata is a ``ValueError`` there, and so is any later step on which it
gives such outputs: the caller's ``finally`` then stops the base. onnxruntime's own errors
come as ``ValueError`` too, naming the file.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from fedclient.model_check import probe_observations
from fedclient.spaces import describe_space, same_space, space_from

OUTPUTS = ("action", "values")
"""The graph's outputs, run by name."""
_ACTION_TYPES = {"Discrete": "tensor(int64)", "Box": "tensor(float)"}
"""The ``action`` output's ONNX type for each kind of action space."""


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
            self._actions = space_from(self.action_space)
            observations = space_from(self.observation_space)
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(
                f"{path}: not a fedrl policy (its metadata lacks or garbles {exc}); write it "
                "with fedclient export"
            ) from exc
        self.path = path
        self.discrete = self.action_space["type"] == "Discrete"
        self._size = int(np.prod(self.observation_space["shape"]))
        self._check_graph()
        self._dry_run(probe_observations(observations))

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
        """The action for one observation (an int, or a float32 array within the box);
        ``ValueError`` if the graph gives non-finite values or an action outside the space."""
        x = np.asarray(obs, dtype=np.float32).reshape(1, self._size)
        action, values = self._run(x)
        problem = self._problem(action, values)
        if problem is not None:
            raise ValueError(f"{self.path}: {problem} for the observation {x[0].tolist()}")
        return int(action[0]) if self.discrete else np.asarray(action[0], dtype=np.float32)

    def outputs(self, obs: npt.ArrayLike) -> tuple[npt.NDArray[Any], npt.NDArray[np.float32]]:
        """Both outputs (actions, values) for a batch of observations ``(B, obs_dim)``, as the
        graph gives them (unchecked)."""
        x = np.asarray(obs, dtype=np.float32).reshape(-1, self._size)
        action, values = self._run(x)
        return action, np.asarray(values, dtype=np.float32)

    def _run(self, x: npt.NDArray[np.float32]) -> tuple[npt.NDArray[Any], npt.NDArray[Any]]:
        try:
            action, values = self.session.run(list(OUTPUTS), {"obs": x})
        except Exception as exc:  # onnxruntime's errors are not ValueErrors
            raise ValueError(f"{self.path}: the ONNX policy failed to run: {exc}") from exc
        return np.asarray(action), np.asarray(values)

    def _check_graph(self) -> None:
        """``ValueError`` unless the graph's inputs and outputs are the ones export writes."""
        inputs = [(i.name, i.type, list(i.shape)) for i in self.session.get_inputs()]
        if len(inputs) != 1 or inputs[0][:2] != ("obs", "tensor(float)"):
            raise ValueError(
                f"{self.path}: the graph must take one float32 input 'obs', it takes "
                f"{_described(inputs)}"
            )
        shape = inputs[0][2]
        if len(shape) != 2 or shape[1] != self._size:
            raise ValueError(
                f"{self.path}: the graph's input 'obs' has shape {shape}, but its metadata's "
                f"observation space needs (batch, {self._size})"
            )
        outputs = {o.name: o.type for o in self.session.get_outputs()}
        missing = [name for name in OUTPUTS if name not in outputs]
        if missing:
            raise ValueError(
                f"{self.path}: the graph lacks the output(s) {', '.join(missing)} "
                f"(it gives {', '.join(outputs) or 'none'})"
            )
        wanted = _ACTION_TYPES[self.action_space["type"]]
        if outputs["action"] != wanted:
            raise ValueError(
                f"{self.path}: the graph's 'action' is {outputs['action']}, but a "
                f"{self.action_space['type']} action space needs {wanted}"
            )

    def _dry_run(self, probes: npt.NDArray[Any]) -> None:
        """``ValueError`` unless the graph's outputs on ``probes`` are fit to drive."""
        action, values = self._run(np.asarray(probes, dtype=np.float32).reshape(-1, self._size))
        problem = self._problem(action, values)
        if problem is not None:
            raise ValueError(f"{self.path}: {problem} on probe observations; refusing to drive")

    def _problem(self, action: npt.NDArray[Any], values: npt.NDArray[Any]) -> str | None:
        """Why a batch of outputs must not drive a base, or None."""
        if values.dtype.kind != "f" or not np.isfinite(values).all():
            return "the policy gives non-finite values (NaN or infinite Q-values or logits)"
        if not _within(action, self._actions, len(values)):
            return f"the policy gives actions outside its action space {_short(self.action_space)}"
        return None


def _within(action: npt.NDArray[Any], space: gym.Space[Any], batch: int) -> bool:
    """Whether ``action`` is a batch of ``batch`` actions of ``space``. A Box's bounds get a
    float32 rounding's slack (``low + (unit + 1) / 2 * (high - low)`` may miss ``high`` by an
    ulp; the task clips to its box anyway)."""
    if isinstance(space, gym.spaces.Discrete):
        start = int(space.start)
        return bool(
            action.shape == (batch,)
            and action.dtype.kind in "iu"
            and ((action >= start) & (action < start + int(space.n))).all()
        )
    if not isinstance(space, gym.spaces.Box):  # (space_from gives Box or Discrete only)
        return False
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    slack = np.float32(1e-6) * np.maximum(1, np.maximum(np.abs(low), np.abs(high)))
    return bool(
        action.shape == (batch, *space.shape)
        and action.dtype.kind == "f"
        and np.isfinite(action).all()
        and ((action >= low - slack) & (action <= high + slack)).all()
    )


def _described(inputs: list[tuple[str, str, list[Any]]]) -> str:
    return ", ".join(f"{name!r} ({kind}, {shape})" for name, kind, shape in inputs) or "none"


def _short(space: dict[str, Any]) -> str:
    if space["type"] == "Discrete":
        return f"Discrete({space['n']})"
    return f"Box(shape={tuple(space['shape'])}, low={space['low']}, high={space['high']})"
