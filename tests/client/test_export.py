"""``fedclient export``: ONNX and TorchScript policies equal to the torch policy, with their
spaces and normalisation in the file's metadata."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
import torch

from fedclient.cli import main
from fedclient.config import parse_robot_config
from fedclient.envs import make_env
from fedclient.export import _onnx_bytes, _verify_onnx, export, sample_observations
from fedclient.learner import make_learner
from fedclient.learner.base import PolicyExporter
from fedclient.model_io import load_model_card, save_model, save_model_card
from fedclient.onnx_policy import OnnxPolicy

CASES = {
    "ddqn": ({"type": "ddqn", "hidden_sizes": [32, 16]}, {}),
    "ppo-discrete": ({"type": "ppo", "hidden_sizes": [32]}, {}),
    "ppo-continuous": ({"type": "ppo", "hidden_sizes": [32]}, {"actions": "continuous"}),
}


def _trained(tmp_path: Path, case: str) -> tuple[Any, Path, Any]:
    """A robot config, its saved model (with a non-trivial normaliser for PPO) and learner."""
    learner_options, task = CASES[case]
    cfg = parse_robot_config(
        {
            "robot": {"id": "x", "out": str(tmp_path)},
            "learner": learner_options,
            "task": task,
            "train": {"max_episode_steps": 30},
        }
    )
    env = make_env(cfg)
    try:
        learner = make_learner(cfg.learner_type, cfg.learner, env.observation_space,
                               env.action_space)  # fmt: skip
        weights = learner.get_weights()
        rng = np.random.default_rng(0)
        for name, value in weights.items():  # a model far from its initialisation
            weights[name] = value + rng.normal(0, 0.3, value.shape).astype(np.float32)
        if "obs_norm.var" in weights:
            var = rng.uniform(0.1, 3.0, weights["obs_norm.var"].shape)
            weights["obs_norm.var"] = var.astype(np.float32)
        learner.set_weights(weights)
        save_model(tmp_path / "model.npz", learner.get_weights())
        save_model_card(tmp_path / "model.json", cfg, env)
    finally:
        env.close()
    return cfg, tmp_path / "model.npz", learner


@pytest.mark.parametrize("case", list(CASES))
def test_onnx_outputs_match_torch_on_1000_observations(tmp_path: Path, case: str) -> None:
    _, model, learner = _trained(tmp_path, case)
    path = export(model, "onnx")
    assert path == tmp_path / "policy.onnx"
    card = load_model_card(tmp_path / "model.json")
    obs = sample_observations(card, 1000, seed=7)
    policy = OnnxPolicy(path)
    actions, values = policy.outputs(obs)
    assert isinstance(learner, PolicyExporter)
    with torch.no_grad():
        want_actions, want_values = learner.export_policy().module(torch.from_numpy(obs))
    assert values.shape == tuple(want_values.shape) and len(values) == 1000
    np.testing.assert_allclose(values, want_values.numpy(), rtol=0, atol=1e-5)
    if policy.discrete:
        assert actions.dtype == np.int64
        assert (actions == want_actions.numpy()).mean() > 0.999  # ties aside
    else:
        np.testing.assert_allclose(actions, want_actions.numpy(), rtol=0, atol=1e-5)
        low, high = np.array(card["action_space"]["low"]), np.array(card["action_space"]["high"])
        assert (actions >= low - 1e-6).all() and (actions <= high + 1e-6).all()
    # the learner's own greedy action is the file's, one observation at a time
    agent: Any = getattr(learner, "agent", None)
    greedy = agent.act_greedy if case.startswith("ppo") else lambda o: agent.act(o, greedy=True)
    for o in obs[:20]:
        np.testing.assert_allclose(policy(o), greedy(o), atol=1e-5)


def test_the_metadata_records_spaces_and_normalisation(tmp_path: Path) -> None:
    _, model, learner = _trained(tmp_path, "ppo-continuous")
    proto = onnx.load(str(export(model, "onnx", tmp_path / "p.onnx")))
    meta = {p.key: json.loads(p.value) for p in proto.metadata_props}
    assert meta["fedrl.observation_space"]["shape"] == [7]
    assert meta["fedrl.action_space"] == {
        "type": "Box",
        "shape": [2],
        "low": [0.0, -1.5],
        "high": [0.5, 1.5],
        "dtype": "float32",
    }
    norm = meta["fedrl.normalisation"]
    assert norm["kind"] == "standardise" and norm["clip"] == 10.0
    np.testing.assert_allclose(norm["var"], learner.get_weights()["obs_norm.var"], rtol=1e-6)
    assert meta["fedrl.learner"]["type"] == "ppo" and meta["fedrl.values"] == "action_mean"
    assert (
        meta["fedrl.env"] == "fedrl/Navigation-v0" and meta["fedrl.task"]["actions"] == "continuous"
    )


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
def test_torchscript_policies_carry_the_same_metadata(tmp_path: Path) -> None:
    _, model, learner = _trained(tmp_path, "ddqn")
    path = export(model, "torchscript")
    extra = {"fedrl.json": ""}
    module = torch.jit.load(str(path), _extra_files=extra)  # type: ignore[no-untyped-call]
    meta = json.loads(extra["fedrl.json"])
    assert json.loads(meta["fedrl.action_space"]) == {"type": "Discrete", "n": 3, "start": 0}
    assert json.loads(meta["fedrl.normalisation"]) is None
    obs = torch.from_numpy(sample_observations(load_model_card(model.with_name("model.json")), 50))
    with torch.no_grad():
        torch.testing.assert_close(module(obs)[1], learner.export_policy().module(obs)[1])


def test_the_command_line_and_its_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, model, _ = _trained(tmp_path, "ddqn")
    assert main(["export", "--model", str(model), "--out", str(tmp_path / "a.onnx")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(tmp_path / "a.onnx")
    missing = tmp_path / "other" / "nonexist.npz"  # the model file is named, not its card
    assert main(["export", "--model", str(missing)]) == 2
    err = capsys.readouterr().err
    assert f"{missing}: cannot read model" in err and "model card" not in err
    (tmp_path / "model.json").unlink()
    assert main(["export", "--model", str(model)]) == 2
    assert "model.json: cannot read the model card" in capsys.readouterr().err
    robot = tmp_path / "robot.toml"
    robot.write_text('[learner]\ntype = "ddqn"\nhidden_sizes = [32, 16]\n')
    assert main(["export", "--model", str(model), "--config", str(robot)]) == 0
    robot.write_text('[learner]\ntype = "ddqn"\nhidden_sizes = [8]\n')  # not this model
    assert main(["export", "--model", str(model), "--config", str(robot)]) == 2
    assert "model.npz: weights do not match the network" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_a_model_with_nan_outputs_is_not_exported(tmp_path: Path, fmt: str) -> None:
    # Prepare: finite weights (x 1e30) that give NaN Q-values, whose argmax is "forward"
    _, model, learner = _trained(tmp_path, "ddqn")
    weights = {k: v * np.float32(1e30) for k, v in learner.get_weights().items()}
    assert all(np.isfinite(w).all() for w in weights.values())
    save_model(model, weights)
    # Execute / Assert: refused as the robot refuses such a global model; no file written
    with pytest.raises(ValueError, match=r"non-finite outputs .* on probe observations; not"):
        export(model, fmt)
    assert list(tmp_path.glob("policy.*")) == []


class _NanValues(torch.nn.Module):
    """A policy module whose values are NaN on every observation (as 1e30 weights give)."""

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        values = obs[:, :3] * float("nan")
        return values.argmax(dim=-1), values


def test_the_onnx_check_refuses_nan_values_that_torch_gives_too(tmp_path: Path) -> None:
    card = load_model_card(_trained(tmp_path, "ddqn")[1].with_name("model.json"))
    module = _NanValues()
    data = _onnx_bytes(module, torch.zeros(1, 7), {})
    # NaN in both: |NaN - NaN| is NaN, and NaN > 1e-5 is False
    with pytest.raises(ValueError, match="non-finite values"):
        _verify_onnx(data, module, card)
