"""Robot TOML validation: errors name the file, the section and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from fedclient.config import load_robot_config, parse_robot_config


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_minimal_file_gets_documented_defaults(tmp_path: Path) -> None:
    cfg = load_robot_config(_write(tmp_path, '[robot]\nid = "r1"\nout = "o"\n'))
    assert cfg.robot.id == "r1"
    assert cfg.out_dir == tmp_path / "o"  # relative to the file
    assert cfg.train.episodes == 800 and cfg.train.episodes_per_round == 200
    assert cfg.bridge_type == "sim" and dict(cfg.bridge_options) == {}
    assert cfg.learner.hidden_sizes == (128, 128, 64, 64, 32, 32)


def test_bridge_section_is_type_plus_options(tmp_path: Path) -> None:
    cfg = load_robot_config(_write(tmp_path, '[bridge]\ntype = "sim"\nlayout = "maze"\n'))
    assert cfg.bridge_type == "sim" and dict(cfg.bridge_options) == {"layout": "maze"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[robots]\nid = 'x'\n", r"unknown section\(s\) \['robots'\]"),
        ("[robot]\nname = 'x'\n", r"\[robot\]: unknown option 'name'; known options: id, seed"),
        ("[robot]\nseed = 'one'\n", r"\[robot\]: seed must be an integer, got 'one'"),
        ("[robot]\nid = 'robot 1'\n", r"\[robot\]: id must be 1-128 characters of letters"),
        ("[train]\nepisodes = 0\n", r"\[train\]: episodes must be a positive integer"),
        ("[server]\naddress = 'nowhere'\n", r"\[server\]: address must be HOST:PORT"),
        ("[train]\nmax_episode_steps = 0\n", r"\[train\]: max_episode_steps must be a positive"),
        (
            "[learner]\ntype = 'sac'\n",
            r"\[learner\]: unknown learner 'sac'; registered learners: ddqn, ppo",
        ),
        ("[learner]\ngamma = 1.5\n", r"\[learner\]: .*gamma"),
        ("[learner]\nwidth = 3\n", r"\[learner\]: .*width"),
        ("[task]\nforward_speed = -1.0\n", r"\[task\]: .*forward_speed"),
        ("[bridge]\ntype = 3\n", r"\[bridge\].type must be a string"),
        ("robot = 3\n", r"\[robot\] must be a table"),
        ("[robot\n", "invalid TOML"),
    ],
)
def test_errors_name_file_section_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as info:
        load_robot_config(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[robot]\nattack = 'sign_flip'\n", r"\[robot\]\.attack is not a robot setting.*fedsim"),
        ("[robot]\nattack_scale = 10.0\n", r"\[robot\]\.attack_scale is not a robot setting"),
        ("[robot]\nepisode_delay = 0.5\n", r"\[robot\]\.episode_delay is not a robot setting"),
        ("[train]\neval_max_steps = 200\n", r"\[train\]\.eval_max_steps is gone.*max_episode"),
        ("[task]\nmax_steps = 200\n", r"\[task\]\.max_steps moved.*\[train\] max_episode_steps"),
    ],
)
def test_experiment_knobs_and_old_keys_are_refused_with_a_pointer(
    tmp_path: Path, text: str, message: str
) -> None:
    # a production robot's file cannot make it Byzantine or slow: those are fedsim's hooks
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as info:
        load_robot_config(path)
    assert str(path) in str(info.value)


def test_learner_section_is_type_plus_options(tmp_path: Path) -> None:
    cfg = load_robot_config(_write(tmp_path, '[learner]\ntype = "ddqn"\ngamma = 0.5\n'))
    assert cfg.learner_type == "ddqn" and cfg.learner.gamma == 0.5
    default = load_robot_config(_write(tmp_path, "[learner]\ngamma = 0.5\n"))  # ddqn by default
    assert (default.learner_type, default.learner) == (cfg.learner_type, cfg.learner)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read config file"):
        load_robot_config(tmp_path / "nope.toml")


def test_parse_without_a_file_has_no_prefix() -> None:
    with pytest.raises(ValueError, match=r"^\[train\]: eval_episodes"):
        parse_robot_config({"train": {"eval_episodes": -3}})


def test_example_robots_differ_only_in_their_bridge() -> None:
    # sim-to-real is a configuration change: the shipped examples prove it
    root = Path(__file__).resolve().parents[2] / "examples"
    kinds = ("sim", "ros2", "can", "agilex", "cia402")
    configs = {kind: load_robot_config(root / f"robot-{kind}.toml") for kind in kinds}
    sim = configs["sim"]
    for kind, cfg in configs.items():
        assert cfg.bridge_type == ("can" if kind in ("agilex", "cia402") else kind)
        assert (cfg.robot, cfg.server, cfg.train, cfg.learner, cfg.task) == (
            sim.robot,
            sim.server,
            sim.train,
            sim.learner,
            sim.task,
        )
    # and each [bridge] section is valid for its bridge
    pytest.importorskip("rclpy")
    pytest.importorskip("can")
    from bridges.options import build_options
    from bridges.real_robot import parse_options
    from bridges.ros2 import Ros2Config

    build_options(Ros2Config, configs["ros2"].bridge_options, owner="ros2")
    for kind in ("can", "agilex", "cia402"):
        _, _, profile = parse_options(dict(configs[kind].bridge_options))
        assert profile.name == {"can": "dbc"}.get(kind, kind)


HOVER = "hovering near the target worth"


def test_the_default_learner_and_task_prefer_the_goal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Execute: a robot file with no [learner] or [task] section
    with caplog.at_level("WARNING", logger="fedclient.config"):
        cfg = load_robot_config(_write(tmp_path, '[robot]\nid = "r1"\n'))
    # Assert: hovering (0.1 a step) is worth 0.1 / (1 - gamma) = 2, the goal 10
    assert (cfg.learner.gamma, cfg.task.goal_reward, cfg.task.progress_reward) == (0.95, 10.0, 0.1)
    assert cfg.task.progress_reward / (1 - cfg.learner.gamma) < cfg.task.goal_reward
    assert HOVER not in caplog.text


@pytest.mark.parametrize(
    ("learner", "task", "worth"),
    [
        ("gamma = 0.99", "goal_reward = 1.0", "10"),  # the old defaults: 0% greedy success
        ("gamma = 0.9", "goal_reward = 1.0", "1"),  # the paper's: a tie is enough to hover
        ("gamma = 0.99", "", "10"),  # exactly the default goal of 10
        ('type = "ppo"', "", "10"),  # PPO's default gamma is 0.99
        ("gamma = 1.0", "", "inf"),
    ],
)
def test_a_learner_that_would_rather_hover_is_warned_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, learner: str, task: str, worth: str
) -> None:
    path = _write(tmp_path, f"[learner]\n{learner}\n[task]\n{task}\n")
    with caplog.at_level("WARNING", logger="fedclient.config"):
        load_robot_config(path)
    assert f"{path}: " in caplog.text and f"{HOVER} {worth} " in caplog.text
    assert "at least the goal_reward" in caplog.text


@pytest.mark.parametrize(
    ("learner", "task"),
    [
        ("gamma = 0.8", "goal_reward = 1.0"),  # hovering worth 0.5 < 1
        ("gamma = 0.99", "goal_reward = 10.01"),
        ("gamma = 0.99", 'goal_reward = 1.0\nprogress_reference = "previous"'),  # cannot hover
        ("gamma = 0.99", "goal_reward = 1.0\nprogress_reward = 0.0"),
    ],
)
def test_a_goal_worth_more_than_hovering_is_not_warned_of(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, learner: str, task: str
) -> None:
    with caplog.at_level("WARNING", logger="fedclient.config"):
        load_robot_config(_write(tmp_path, f"[learner]\n{learner}\n[task]\n{task}\n"))
    assert HOVER not in caplog.text
