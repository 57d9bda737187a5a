"""What a handed-over model or policy file must pass before it may move a base.

``fedclient drive`` refuses a policy file whose graph does not fit its metadata, that gives
non-finite values (argmax of NaN is "forward") or actions outside its space, or that was
trained for another task, before the bridge is built; a step on which the graph gives NaN
stops the drive. ``fedclient eval --model`` runs the robot's model check first. The robot is
the kinematic test bridge with its commands recorded: the tests assert that nothing moved.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

import bridges
from fedclient.cli import main
from fedclient.drive import task_changes
from fedclient.learner import learner_config, make_learner
from fedclient.model_io import save_model
from fedclient.onnx_policy import OnnxPolicy
from fedclient.spaces import describe_space
from fedclient.task import NavigationConfig, NavigationEnv
from fedclient.task.navigation import LEFT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bridges"))
from kinematic import KinematicBridge

OBS = 7
"""The paper's observation: the kinematic robot's (no rays, no velocity)."""


class RecordingBridge(KinematicBridge):
    """The kinematic base, remembering every command it was given."""

    built: ClassVar[list[RecordingBridge]] = []

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.commands: list[tuple[float, float]] = []
        RecordingBridge.built.append(self)

    def _step(self, linear: float, angular: float, timeout: float | None) -> Any:
        self.commands.append((linear, angular))
        return super()._step(linear, angular, timeout)


@pytest.fixture
def robot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A robot file whose bridge is a :class:`RecordingBridge` (``RecordingBridge.built``)."""
    RecordingBridge.built = []
    monkeypatch.setattr(bridges, "make_bridge", lambda name, **options: RecordingBridge(**options))
    path = tmp_path / "robot.toml"
    path.write_text(
        '[robot]\nid = "checked"\nseed = 3\nout = "out"\n[train]\nmax_episode_steps = 5\n'
        'eval_episodes = 2\n[learner]\ntype = "ddqn"\nhidden_sizes = [16]\n'
        '[bridge]\ntype = "kinematic"\n'
    )
    return path


def _moved() -> list[tuple[float, float]]:
    """Every non-zero command any bridge built in the test was given."""
    return [c for b in RecordingBridge.built for c in b.commands if c != (0.0, 0.0)]


def _robot_spaces() -> tuple[Any, Any]:
    """The kinematic robot's observation and action spaces."""
    env = NavigationEnv(KinematicBridge(), owns_bridge=True)
    env.close()
    return env.observation_space, env.action_space


def _spaces() -> dict[str, str]:
    observations, actions = _robot_spaces()
    return {
        "fedrl.observation_space": json.dumps(describe_space(observations)),
        "fedrl.action_space": json.dumps(describe_space(actions)),
    }


def _tensor(name: str, kind: int, shape: list[Any]) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, kind, shape)


OBS_IN = _tensor("obs", TensorProto.FLOAT, ["batch", OBS])
ACTION_OUT = _tensor("action", TensorProto.INT64, ["batch"])
VALUES_OUT = _tensor("values", TensorProto.FLOAT, ["batch", 3])
ARGMAX = helper.make_node("ArgMax", ["values"], ["action"], axis=1, keepdims=0)


def _graph(
    path: Path,
    nodes: list[onnx.NodeProto],
    constants: dict[str, Any],
    *,
    inputs: tuple[onnx.ValueInfoProto, ...] = (OBS_IN,),
    outputs: tuple[onnx.ValueInfoProto, ...] = (ACTION_OUT, VALUES_OUT),
    task: dict[str, Any] | None = None,
) -> Path:
    """An ONNX policy file of ``nodes`` with fedrl metadata for the kinematic robot's spaces
    and ``task`` (default: its [task] defaults)."""
    init = [numpy_helper.from_array(np.asarray(v), name) for name, v in constants.items()]
    graph = helper.make_graph(nodes, "policy", list(inputs), list(outputs), init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    task = dataclasses.asdict(NavigationConfig()) if task is None else task
    meta = {**_spaces(), "fedrl.task": json.dumps(task), "fedrl.env": '"fedrl/Navigation-v0"'}
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path


def _affine(path: Path, bias: list[float], **options: Any) -> Path:
    """``values = obs @ 0 + bias``, ``action = argmax(values)``: a constant policy."""
    nodes = [
        helper.make_node("MatMul", ["obs", "w"], ["h"]),
        helper.make_node("Add", ["h", "b"], ["values"]),
        ARGMAX,
    ]
    w = np.zeros((OBS, 3), np.float32)
    return _graph(path, nodes, {"w": w, "b": np.asarray(bias, np.float32)}, **options)


def _nan_at_origin(path: Path) -> Path:
    """Rotates left, except where the robot's x is exactly 0 (where the kinematic robot
    starts): there ``0 * (1 / x)`` makes every value NaN. Random probes never hit x = 0."""
    nodes = [
        helper.make_node("Slice", ["obs", "zero", "one", "one"], ["x"]),
        helper.make_node("Reciprocal", ["x"], ["r"]),
        helper.make_node("Mul", ["r", "zeros"], ["z"]),
        helper.make_node("Add", ["z", "left"], ["values"]),
        ARGMAX,
    ]
    constants = {
        "zero": np.array([0], np.int64),
        "one": np.array([1], np.int64),
        "zeros": np.zeros((1, 3), np.float32),
        "left": np.array([0.0, 1.0, 0.0], np.float32),
    }
    return _graph(path, nodes, constants)


def _drive(robot: Path, policy: Path, *extra: str) -> int:
    return main(["drive", "--config", str(robot), "--policy", str(policy), *extra])


# -- non-finite values (review finding 2) --------------------------------------------------------


def test_a_policy_with_nan_values_is_refused_before_the_bridge_is_built(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _affine(tmp_path / "nan.onnx", [np.nan, np.nan, np.nan])  # argmax: 0, forward
    assert _drive(robot, policy) == 2
    err = capsys.readouterr().err
    assert "non-finite values" in err and "probe observations" in err
    assert RecordingBridge.built == []  # refused before any bridge existed: nothing moved


def test_a_step_with_nan_values_stops_the_drive_with_nothing_commanded(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Prepare: finite on every probe observation, NaN where the robot starts
    policy = _nan_at_origin(tmp_path / "origin.onnx")
    assert OnnxPolicy(policy)(np.full(OBS, 0.5, np.float32)) == LEFT
    with pytest.raises(ValueError, match=r"non-finite values \(.*\) for the observation \[0.0, "):
        OnnxPolicy(policy)(np.zeros(OBS, np.float32))
    # Execute
    status = _drive(robot, policy)
    # Assert: the first step raised; the base got no command from the policy at all
    assert status == 2
    assert "Q-values or logits) for the observation [0.0, 0.0" in capsys.readouterr().err
    assert len(RecordingBridge.built) == 1 and _moved() == []
    assert RecordingBridge.built[0].closed_calls == 1


def test_actions_outside_the_action_space_are_refused(robot: Path, tmp_path: Path) -> None:
    nodes = [
        helper.make_node("MatMul", ["obs", "w"], ["values"]),
        helper.make_node("ArgMax", ["values"], ["a"], axis=1, keepdims=0),
        helper.make_node("Add", ["a", "seven"], ["action"]),  # finite values, action 7
    ]
    constants = {"w": np.zeros((OBS, 3), np.float32), "seven": np.array(7, np.int64)}
    path = _graph(tmp_path / "seven.onnx", nodes, constants)
    with pytest.raises(ValueError, match=r"actions outside its action space Discrete\(3\)"):
        OnnxPolicy(path)
    assert _drive(robot, path) == 2 and RecordingBridge.built == []


def test_eval_refuses_a_model_with_nan_q_values(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Prepare: finite weights (x 1e30) whose Q-values are NaN: argmax would be "forward"
    config = learner_config("ddqn", {"hidden_sizes": [16]})
    learner = make_learner("ddqn", config, *_robot_spaces())
    weights = {k: v * np.float32(1e30) for k, v in learner.get_weights().items()}
    assert all(np.isfinite(w).all() for w in weights.values())
    save_model(tmp_path / "model.npz", weights)
    out = tmp_path / "eval"
    # Execute
    status = main(["eval", "--config", str(robot), "--model", str(tmp_path / "model.npz"),
                   "--out", str(out)])  # fmt: skip
    # Assert
    assert status == 2
    assert "non-finite outputs" in capsys.readouterr().err
    assert _moved() == [] and not (out / "eval.jsonl").exists()


# -- the graph itself (review finding 5) ---------------------------------------------------------


def _mismatched(path: Path, case: str) -> Path:
    """A policy file whose graph does not fit its metadata or fails to run."""
    lift = [helper.make_node("MatMul", ["obs", "w"], ["values"]), ARGMAX]
    w7 = {"w": np.zeros((OBS, 3), np.float32)}
    if case == "nine inputs":  # the review's: a 7-input graph relabelled, or the other way
        w9 = {"w": np.zeros((9, 3), np.float32)}
        return _graph(path, lift, w9, inputs=(_tensor("obs", TensorProto.FLOAT, ["b", 9]),))
    if case == "input name":
        nodes = [helper.make_node("MatMul", ["x", "w"], ["values"]), ARGMAX]
        return _graph(path, nodes, w7, inputs=(_tensor("x", TensorProto.FLOAT, ["b", OBS]),))
    if case == "two inputs":
        extra = _tensor("hidden", TensorProto.FLOAT, ["b", 4])
        return _graph(path, lift, w7, inputs=(OBS_IN, extra))
    if case == "int input":
        nodes = [helper.make_node("Cast", ["obs"], ["f"], to=TensorProto.FLOAT)]
        nodes += [helper.make_node("MatMul", ["f", "w"], ["values"]), ARGMAX]
        return _graph(path, nodes, w7, inputs=(_tensor("obs", TensorProto.INT64, ["b", OBS]),))
    if case == "no values":
        nodes = [helper.make_node("MatMul", ["obs", "w"], ["q"])]
        nodes += [helper.make_node("ArgMax", ["q"], ["action"], axis=1, keepdims=0)]
        return _graph(path, nodes, w7, outputs=(ACTION_OUT,))
    if case == "no action":
        return _graph(path, lift[:1], w7, outputs=(VALUES_OUT,))
    assert case == "fails to run"  # 7 values per row cannot be reshaped to rows of 5
    nodes = [helper.make_node("Reshape", ["obs", "five"], ["r"])]
    nodes += [helper.make_node("Slice", ["r", "zero", "three", "one"], ["values"]), ARGMAX]
    constants = {k: np.array(v, np.int64) for k, v in
                 {"five": [-1, 5], "zero": [0], "three": [3], "one": [1]}.items()}  # fmt: skip
    return _graph(path, nodes, constants)


MISMATCHES = {
    "nine inputs": "input 'obs' has shape ['b', 9], but its metadata's observation space "
    "needs (batch, 7)",
    "input name": "must take one float32 input 'obs', it takes 'x'",
    "two inputs": "must take one float32 input 'obs', it takes 'obs' (tensor(float)",
    "int input": "must take one float32 input 'obs', it takes 'obs' (tensor(int64)",
    "no values": "lacks the output(s) values (it gives action)",
    "no action": "lacks the output(s) action (it gives values)",
    "fails to run": "the ONNX policy failed to run: ",
}


@pytest.mark.parametrize("case", list(MISMATCHES))
def test_a_graph_that_does_not_fit_its_metadata_is_refused_before_the_bridge_is_built(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    path = _mismatched(tmp_path / "bad.onnx", case)
    with pytest.raises(ValueError) as refused:
        OnnxPolicy(path)
    assert str(refused.value).startswith(f"{path}: ") and MISMATCHES[case] in str(refused.value)
    assert _drive(robot, path) == 2  # "error: ...", not an onnxruntime traceback
    assert MISMATCHES[case] in capsys.readouterr().err
    assert RecordingBridge.built == []  # no recover(), nothing moved


def test_a_float_action_for_discrete_actions_is_refused(tmp_path: Path) -> None:
    nodes = [helper.make_node("MatMul", ["obs", "w"], ["values"]),
             helper.make_node("Identity", ["values"], ["action"])]  # fmt: skip
    path = _graph(tmp_path / "f.onnx", nodes, {"w": np.zeros((OBS, 3), np.float32)},
                  outputs=(_tensor("action", TensorProto.FLOAT, ["b", 3]), VALUES_OUT))  # fmt: skip
    with pytest.raises(ValueError, match=r"'action' is tensor\(float\), but a Discrete"):
        OnnxPolicy(path)


def test_outputs_are_read_by_name_not_position(tmp_path: Path) -> None:
    path = _affine(tmp_path / "swapped.onnx", [0.0, 0.0, 1.0], outputs=(VALUES_OUT, ACTION_OUT))
    policy = OnnxPolicy(path)
    assert policy(np.zeros(OBS, np.float32)) == 2
    actions, values = policy.outputs(np.zeros((4, OBS), np.float32))
    assert actions.tolist() == [2] * 4 and values.shape == (4, 3)


# -- the task the policy was trained for (review finding 4) --------------------------------------


def _trained_for(tmp_path: Path, **task: Any) -> Path:
    recorded = dataclasses.asdict(NavigationConfig(**task))
    return _affine(tmp_path / "other.onnx", [0.0, 1.0, 0.0], task=recorded)  # always LEFT


def test_a_discrete_policy_for_other_speeds_or_period_is_refused(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the same Discrete(3) and observation space: only the recorded task tells them apart
    policy = _trained_for(tmp_path, forward_speed=0.2, turn_speed=0.5, control_period=0.1)
    assert _drive(robot, policy) == 2
    err = capsys.readouterr().err
    assert "not trained for this robot's [task]" in err
    assert "control_period 0.1 -> 0.2; forward_speed 0.2 -> 0.5; turn_speed 0.5 -> 1.5" in err
    assert "--allow-task-change" in err
    assert RecordingBridge.built == []


def test_allow_task_change_drives_it_and_says_so(
    robot: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    policy = _trained_for(tmp_path, turn_speed=0.5)
    with caplog.at_level(logging.WARNING, logger="fedclient.drive"):
        assert _drive(robot, policy, "--allow-task-change", "--episodes", "1") == 0
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("on another task: turn_speed 0.5 -> 1.5" in m for m in warned)
    summary = json.loads((tmp_path / "out" / "drive_summary.json").read_text())
    assert summary["task_changed"] == ["turn_speed 0.5 -> 1.5"]
    assert _moved() and all(c == (0.0, 1.5) for c in _moved())  # the robot's turn speed


def test_a_file_that_records_no_task_needs_the_flag(
    robot: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    policy = _affine(tmp_path / "untold.onnx", [0.0, 1.0, 0.0])
    model = onnx.load(str(policy))
    for entry in model.metadata_props:
        if entry.key == "fedrl.task":
            entry.value = "null"  # as export writes for a Gymnasium environment's policy
    onnx.save(model, str(policy))
    assert _drive(robot, policy) == 2
    assert "untold.onnx records no task (fedrl.task)" in capsys.readouterr().err
    assert RecordingBridge.built == []
    assert _drive(robot, policy, "--allow-task-change", "--episodes", "1") == 0
    summary = json.loads((tmp_path / "out" / "drive_summary.json").read_text())
    assert summary["task_changed"] == ["the file records no task"]


def test_which_task_fields_count() -> None:
    robot = NavigationConfig()
    same = dataclasses.asdict(robot)
    assert task_changes(same, robot) == []
    # rewards, goal radius and spawn rules change what training saw, not what actions do
    assert task_changes({**same, "goal_radius": 0.5, "step_reward": -0.1}, robot) == []
    # reverse_speed and range_max matter only where continuous actions or rays use them
    assert task_changes({**same, "reverse_speed": 0.3, "range_max": 5.0}, robot) == []
    rays = NavigationConfig(range_rays=8)
    assert task_changes({**dataclasses.asdict(rays), "range_max": 5.0}, rays) == [
        "range_max 5.0 -> 2.0"
    ]
    continuous = NavigationConfig(actions="continuous")
    assert task_changes({**dataclasses.asdict(continuous), "reverse_speed": 0.3}, continuous) == [
        "reverse_speed 0.3 -> 0.0"
    ]
    # a field an older file lacks counts as its default; JSON's 4 is 4.0
    older = {k: v for k, v in same.items() if k != "observe_velocity"}
    assert task_changes({**older, "arena_size": 4}, robot) == []
    assert task_changes(older, NavigationConfig(observe_velocity=True)) == [
        "observe_velocity False -> True"
    ]
    other = {**same, "normalize_observations": True, "actions": "continuous"}
    assert task_changes(other, robot) == [
        "actions continuous -> discrete",
        "normalize_observations True -> False",
    ]
