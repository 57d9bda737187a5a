"""``fedclient export``: a trained model as a policy file a robot computer runs without torch.

    fedclient export --model runs/robot-1/model.npz --format onnx [--out policy.onnx]
    fedclient export --model runs/robot-1/model.npz --format torchscript [--out policy.pt]

The model's card (``model.json`` beside it, written by ``fedclient train`` and ``run``; or
``--config ROBOT.toml`` for a model without one) says which learner made it and for which
spaces; the learner is rebuilt, given the weights, and its greedy policy (the learner's
``export_policy``, observation normalisation included) is written as one graph with

* input ``obs``: float32 ``(batch, obs_dim)``, the observation as the environment gives it;
* output ``action``: int64 ``(batch,)`` for Discrete actions, float32 ``(batch, A)`` within
  the action box for Box actions: what the environment takes;
* output ``values``: float32, the network output the action was chosen from (Q values, logits
  or the Gaussian's mean in [-1, 1] units).

The file's metadata (ONNX ``metadata_props``; TorchScript extra file ``fedrl.json``) holds,
as JSON: ``fedrl.observation_space``, ``fedrl.action_space``, ``fedrl.normalisation`` (what
the graph applies to observations first, or null), ``fedrl.values``, ``fedrl.learner``,
``fedrl.env`` and ``fedrl.task``.

A model a robot would refuse from the server is not exported either: non-finite tensors, or
non-finite outputs on :mod:`fedclient.model_check`'s probe observations (finite 1e30 weights
give NaN Q-values, whose argmax is "forward" on every step), from the learner or from the
policy module. An ONNX file is checked with onnxruntime against torch on observations drawn
from the observation space before it is kept: its values must be finite and within 1e-5.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fedclient.config import RobotConfig
from fedclient.learner import learner_config, make_learner
from fedclient.learner.base import ExportedPolicy, PolicyExporter, Weights
from fedclient.model_check import probe_observations, weights_problem
from fedclient.model_io import load_model, load_model_card, model_card
from fedclient.spaces import space_from
from fedrl.files import write_atomic

FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt"}
METADATA_FORMAT = "1"
ONNX_OPSET = 17
VERIFY_OBSERVATIONS = 256
VERIFY_TOLERANCE = 1e-5


def exported_policy(
    card: dict[str, Any], model: Path, weights: Weights | None = None
) -> ExportedPolicy:
    """The greedy policy of the model at ``model`` (its ``weights`` if already read)
    described by ``card``; ``ValueError`` for a model that is not fit to drive (the robot's
    own model check, then the policy module's outputs on the same probe observations)."""
    options = dict(card["learner"])
    kind = options.pop("type")
    spaces = (space_from(card["observation_space"]), space_from(card["action_space"]))
    learner = make_learner(kind, learner_config(kind, options), *spaces)
    probes = probe_observations(spaces[0])
    weights = load_model(model) if weights is None else weights
    problem = weights_problem(learner, weights, probes)
    if problem is not None:
        raise ValueError(f"{model}: {problem}; not exported")
    if not isinstance(learner, PolicyExporter):
        raise ValueError(f"learner {kind!r} cannot export its policy (no export_policy)")
    policy = learner.export_policy()
    with torch.no_grad():
        outputs = policy.module.eval()(torch.from_numpy(probes.astype(np.float32)))
    if not all(bool(torch.isfinite(output).all()) for output in outputs):
        raise ValueError(
            f"{model}: its policy gives non-finite actions or values on probe observations; "
            "not exported"
        )
    return policy


def metadata(card: dict[str, Any], policy: ExportedPolicy) -> dict[str, str]:
    """The file's metadata: every value a JSON text."""
    values = {
        "format": METADATA_FORMAT,
        "observation_space": card["observation_space"],
        "action_space": card["action_space"],
        "normalisation": policy.normalisation,
        "values": policy.values,
        "learner": card["learner"],
        "env": card["env"],
        "task": card.get("task"),
    }
    return {f"fedrl.{k}": json.dumps(v) for k, v in values.items()}


def export(
    model: Path,
    fmt: str,
    out: Path | None = None,
    *,
    config: RobotConfig | None = None,
    env_card: dict[str, Any] | None = None,
) -> Path:
    """Write the policy of ``model`` as ``fmt`` to ``out`` (default: beside the model, named
    ``policy.onnx`` / ``policy.pt``); returns the path. ``env_card``: the card to use instead
    of ``model.json`` (from ``--config``)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    weights = load_model(model)  # (first: a missing model is named, not its missing card)
    card = env_card if env_card is not None else load_model_card(model.with_name("model.json"))
    policy = exported_policy(card, model, weights)
    out = out if out is not None else model.with_name("policy" + SUFFIX[fmt])
    module = policy.module.eval()
    example = torch.zeros(1, int(np.prod(card["observation_space"]["shape"])))
    meta = metadata(card, policy)
    if fmt == "onnx":
        data = _onnx_bytes(module, example, meta)
        _verify_onnx(data, module, card)
    else:
        data = _torchscript_bytes(module, example, meta)
    write_atomic(out, lambda f: f.write(data))
    return out


def card_from_config(config: RobotConfig) -> dict[str, Any]:
    """A model card for a model of robot ``config`` (its learner, task and bridge)."""
    from fedclient.envs import make_env

    env = make_env(config)
    try:
        return model_card(config, env)
    finally:
        env.close()


def _onnx_bytes(module: torch.nn.Module, example: torch.Tensor, meta: dict[str, str]) -> bytes:
    import onnx

    buffer = io.BytesIO()
    with warnings.catch_warnings():  # the TorchScript-based exporter: deprecated, still exact
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            (example,),
            buffer,  # type: ignore[arg-type]  # a file object is accepted too
            dynamo=False,
            input_names=["obs"],
            output_names=["action", "values"],
            dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}, "values": {0: "batch"}},
            opset_version=ONNX_OPSET,
        )
    proto = onnx.load_from_string(buffer.getvalue())
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "fedrl"
    onnx.checker.check_model(proto)
    data: bytes = proto.SerializeToString()
    return data


def _torchscript_bytes(
    module: torch.nn.Module, example: torch.Tensor, meta: dict[str, str]
) -> bytes:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(module, example)  # type: ignore[no-untyped-call]
        buffer = io.BytesIO()
        torch.jit.save(traced, buffer, _extra_files={"fedrl.json": json.dumps(meta)})
    return buffer.getvalue()


def sample_observations(card: dict[str, Any], n: int, seed: int = 0) -> np.ndarray:
    """``n`` float32 observations drawn uniformly from the observation box (standard normal
    where a bound is infinite)."""
    space = card["observation_space"]
    rng = np.random.default_rng(seed)
    low, high = np.asarray(space["low"]), np.asarray(space["high"])
    finite = np.isfinite(low) & np.isfinite(high)
    draws = rng.standard_normal((n, low.size))
    uniform = rng.uniform(np.where(finite, low, 0), np.where(finite, high, 1), (n, low.size))
    return np.where(finite, uniform, draws).astype(np.float32)


def _verify_onnx(data: bytes, module: torch.nn.Module, card: dict[str, Any]) -> None:
    """onnxruntime's values must be finite and match torch's on observations from the space
    (written so that NaN fails: NaN - NaN compares as nothing)."""
    try:
        import onnxruntime
    except ImportError:  # the file is still valid ONNX (onnx.checker passed)
        return
    obs = sample_observations(card, VERIFY_OBSERVATIONS)
    session = onnxruntime.InferenceSession(data, providers=["CPUExecutionProvider"])
    (values,) = session.run(["values"], {"obs": obs})
    with torch.no_grad():
        expected = module(torch.from_numpy(obs))[1].numpy()
    if not np.isfinite(values).all():
        raise ValueError("the ONNX policy gives non-finite values on observations from its space")
    error = float(np.max(np.abs(values - expected)))
    if not error <= VERIFY_TOLERANCE:
        raise ValueError(f"the ONNX policy differs from torch by {error:.2e} (> 1e-5)")
