"""PPO: GAE by hand, the clipped objective, both action heads, the normaliser, weights,
FedProx, checkpoints, determinism and two short learning checks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from fedclient.learner import make_learner, mean_return, success_rate
from fedclient.learner.base import ConfigChanged, Learner, PolicyExporter, ProximalLearner
from fedclient.learner.episodes import Transition
from fedclient.learner.ppo import PPOAgent, PPOConfig, PPOLearner, gae

SMALL = PPOConfig(hidden_sizes=(16,), rollout_steps=64, minibatch_size=16, epochs=2)
FAST = PPOConfig(**{**SMALL.to_dict(), "epochs": 4, "learning_rate": 3e-3})
"""Quick to learn the tiny tasks below (the shipped defaults are for real tasks)."""


class Target(gym.Env[np.ndarray, Any]):
    """A one-step continuous bandit: reward ``-(a - best)^2`` for an action in ``[0, 2]``."""

    def __init__(self, best: float = 1.5) -> None:
        self.best = best
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(0.0, 2.0, shape=(1,), dtype=np.float32)
        self.actions: list[float] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return np.array([0.5, -0.5], dtype=np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.asarray(action).reshape(-1)[0])
        self.actions.append(a)
        return self.reset()[0], -((a - self.best) ** 2), True, False, {}


# -- the algorithm's parts, by hand -------------------------------------------------------------


def test_gae_by_hand_stops_at_episode_ends() -> None:
    gamma, lam = 0.9, 0.5
    rewards = np.array([1.0, 2.0, 3.0], dtype=np.float32)
    values = np.array([0.5, 1.0, 1.5], dtype=np.float32)
    ends = np.array([0.0, 1.0, 0.0], dtype=np.float32)  # an episode ended after step 1
    adv = gae(rewards, values, ends, last_value=2.0, gamma=gamma, gae_lambda=lam)
    d2 = 3.0 + gamma * 2.0 - 1.5  # bootstraps from last_value
    d1 = 2.0 - 1.0  # the episode ended: nothing after it
    d0 = 1.0 + gamma * 1.0 - 0.5
    assert adv == pytest.approx([d0 + gamma * lam * d1, d1, d2])
    assert gae(rewards, values, ends, 2.0, gamma, 1.0)[0] == pytest.approx(1.0 + 0.9 * 2.0 - 0.5)


def test_a_truncation_bootstraps_from_the_value_of_where_it_cut() -> None:
    agent = PPOAgent(*_corridor_spaces(), SMALL)
    obs, nxt = np.eye(5, dtype=np.float32)[0], np.eye(5, dtype=np.float32)[1]
    for truncated in (False, True):
        agent.act(obs)
        agent.observe(Transition(obs, 1, -0.01, nxt, terminated=False, truncated=truncated))
    stored = agent.rollout.rewards[:2]
    assert stored[0] == pytest.approx(-0.01)
    assert stored[1] == pytest.approx(-0.01 + SMALL.gamma * agent.value(nxt), abs=1e-6)
    assert list(agent.rollout.ends[:2]) == [0.0, 1.0]


def test_the_clipped_objective_gives_no_gradient_beyond_the_clip() -> None:
    """A ratio far above 1 + eps with positive advantages: the clipped term is the minimum and
    constant, so the policy network does not move at all (value and entropy terms off)."""
    cfg = PPOConfig(
        hidden_sizes=(8,),
        value_coef=0.0,
        entropy_coef=0.0,
        max_grad_norm=None,
        normalize_advantages=False,
    )
    agent = PPOAgent(*_corridor_spaces(), cfg)
    before = {k: v.clone() for k, v in agent.net.policy.state_dict().items()}
    obs = torch.eye(5)[:4]
    actions = torch.tensor([1.0, 1.0, 0.0, 1.0])
    with torch.no_grad():
        log_probs = torch.log_softmax(agent.net.policy(obs), -1)
        old = log_probs.gather(1, actions.long().unsqueeze(1)).squeeze(1) - 2.0  # ratio e^2
    advantages = torch.tensor([1.0, 2.0, 0.5, 3.0])
    figures = agent._step(obs, actions, old, torch.zeros(4), advantages, torch.zeros(4))
    assert figures["clip_fraction"] == 1.0
    for name, value in agent.net.policy.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)
    # inside the clip the same advantages do move it
    agent._step(obs, actions, old + 2.0, torch.zeros(4), advantages, torch.zeros(4))
    assert any(not torch.equal(v, before[k]) for k, v in agent.net.policy.state_dict().items())


def test_the_normaliser_tracks_the_observations_it_has_seen() -> None:
    env = gym.make("CartPole-v1")
    agent = PPOAgent(env.observation_space, env.action_space, SMALL)
    seen = []
    obs, _ = env.reset(seed=0)
    for _ in range(SMALL.rollout_steps):
        action = agent.act(obs)
        seen.append(obs)
        nxt, reward, terminated, truncated, _ = env.step(action)
        agent.observe(Transition(obs, action, float(reward), nxt, terminated, truncated))
        obs = nxt if not (terminated or truncated) else env.reset()[0]
    norm = agent.net.obs_norm
    assert norm is not None and agent.updates == 1
    np.testing.assert_allclose(norm.mean.detach(), np.mean(seen, axis=0), atol=1e-4)
    np.testing.assert_allclose(norm.var.detach(), np.var(seen, axis=0), rtol=1e-3, atol=1e-4)
    weights = agent.get_weights()
    np.testing.assert_array_equal(weights["obs_norm.mean"], norm.mean.detach().numpy())


# -- actions ----------------------------------------------------------------------------------


def test_box_actions_are_rescaled_into_the_box_and_greedy_is_the_mean() -> None:
    env = Target()
    learner = PPOLearner(env.observation_space, env.action_space, SMALL)
    learner.train(env, episodes=200, seed=0)
    assert min(env.actions) >= 0.0 and max(env.actions) <= 2.0
    assert len(set(env.actions)) > 100  # a Gaussian draw, not a handful of values
    head = learner.agent.net.policy(learner.agent.net.features(torch.tensor([[0.5, -0.5]])))
    unit = float(head.detach().clamp(-1, 1))
    assert learner.agent.act_greedy(env.reset()[0]) == pytest.approx([1.0 + unit], abs=1e-6)


def test_a_gaussian_policy_learns_where_the_best_action_is() -> None:
    env = Target(best=1.5)
    learner = PPOLearner(env.observation_space, env.action_space, FAST)
    learner.train(env, episodes=2_000, seed=0)
    greedy = learner.evaluate(env, 1)
    assert float(env.actions[-1]) == pytest.approx(1.5, abs=0.1)
    assert greedy[0].total_return > -0.01
    assert learner.agent.net.log_std is not None
    assert float(learner.agent.net.log_std.detach().max()) < 0.0  # it grew surer


def test_spaces_it_cannot_handle_are_refused() -> None:
    box = spaces.Box(0.0, 1.0, shape=(3,))
    with pytest.raises(ValueError, match="observation space must be Box"):
        PPOAgent(spaces.Discrete(3), spaces.Discrete(2))
    with pytest.raises(ValueError, match="Discrete\\(n\\) or a 1-D Box"):
        PPOAgent(box, spaces.MultiBinary(2))
    with pytest.raises(ValueError, match="start at 0"):
        PPOAgent(box, spaces.Discrete(2, start=1))


# -- the protocol -----------------------------------------------------------------------------


def test_it_is_a_registered_learner_with_fedprox_and_export() -> None:
    learner = make_learner("ppo", SMALL, *_corridor_spaces())
    assert isinstance(learner, Learner) and isinstance(learner, ProximalLearner)
    assert isinstance(learner, PolicyExporter)
    names = list(learner.get_weights())
    assert names[0] == "policy.hidden1.weight" and names[-2:] == ["obs_norm.mean", "obs_norm.var"]


def test_every_train_call_ends_with_an_update_and_records_its_figures(corridor: Any) -> None:
    learner = PPOLearner(corridor.observation_space, corridor.action_space, SMALL)
    records = learner.train(corridor, episodes=1, seed=0)  # at most 20 steps < rollout_steps
    assert learner.agent.updates == 1 and learner.agent.rollout.size == 0
    assert {"value", "entropy"} <= set(records[0].stats)
    second = learner.train(corridor, episodes=1)
    assert {"loss", "approx_kl", "clip_fraction", "explained_variance"} <= set(second[0].stats)
    assert second[0].episode == 2 and second[0].seconds > 0
    assert set(learner.metrics()) == {"entropy_loss", "approx_kl"}


def test_set_weights_round_trips_and_refuses_a_foreign_model() -> None:
    a = PPOLearner(*_corridor_spaces(), SMALL)
    b = PPOLearner(*_corridor_spaces(), PPOConfig(**{**SMALL.to_dict(), "seed": 5}))
    b.set_weights(a.get_weights())
    for name, value in a.get_weights().items():
        np.testing.assert_array_equal(b.get_weights()[name], value)
    weights = a.get_weights()
    with pytest.raises(ValueError, match=r"missing \['policy\.output\.bias'\]"):
        b.set_weights({k: v for k, v in weights.items() if k != "policy.output.bias"})
    with pytest.raises(ValueError, match="shape"):
        b.set_weights({**weights, "log_std": np.zeros(2)} if "log_std" in weights else
                      {**weights, "value.output.bias": np.zeros(3)})  # fmt: skip
    with pytest.raises(ValueError, match="non-finite"):
        b.set_weights({**weights, "obs_norm.var": np.full(5, np.nan)})


def test_a_federated_zero_variance_cannot_divide_by_zero() -> None:
    learner = PPOLearner(*_corridor_spaces(), SMALL)
    weights = learner.get_weights()
    learner.set_weights({**weights, "obs_norm.var": np.full(5, -3.0, dtype=np.float32)})
    action = learner.agent.act_greedy(np.eye(5, dtype=np.float32)[0])
    assert action in (0, 1)


def test_a_fedprox_anchor_holds_the_weights_near_it(corridor: Any) -> None:
    moved = {}
    for mu in (0.0, 1e4):
        learner = PPOLearner(corridor.observation_space, corridor.action_space, SMALL)
        anchor = learner.get_weights()
        learner.set_proximal_anchor(anchor, mu)
        learner.train(corridor, episodes=10, seed=0)
        after = learner.get_weights()
        moved[mu] = sum(
            float(np.sum((after[k] - anchor[k]) ** 2)) for k in anchor if "norm" not in k
        )
    assert moved[1e4] < moved[0.0] / 50
    with pytest.raises(ValueError, match="mu"):
        learner.set_proximal_anchor(anchor, -1.0)


def test_save_and_restore_continue_exactly(tmp_path: Path, corridor: Any) -> None:
    cfg = PPOConfig(**{**SMALL.to_dict(), "normalize_rewards": True})
    learner = PPOLearner(corridor.observation_space, corridor.action_space, cfg)
    learner.set_proximal_anchor(learner.get_weights(), 0.1)
    learner.train(corridor, episodes=6, seed=0)
    learner.save(tmp_path)
    expected = learner.train(corridor, episodes=4)
    resumed = PPOLearner(corridor.observation_space, corridor.action_space, SMALL)
    resumed.restore(tmp_path)
    assert resumed.agent.config == cfg and resumed.agent.proximal_anchor[1] == 0.1
    got = resumed.train(corridor, episodes=4)
    assert [r.total_return for r in got] == [r.total_return for r in expected]
    assert [r.episode for r in got] == [r.episode for r in expected]
    for name, value in learner.get_weights().items():
        np.testing.assert_array_equal(resumed.get_weights()[name], value)
    with pytest.raises(ValueError, match="no PPO state"):
        resumed.restore(tmp_path / "nothing")


@pytest.mark.parametrize(
    ("change", "refused"),
    [
        ({"hidden_sizes": (8,)}, "hidden_sizes"),
        ({"normalize_observations": False}, "normalize_observations"),  # (obs_norm.* weights)
    ],
)
def test_restoring_into_another_network_shape_is_refused(
    tmp_path: Path, corridor: Any, change: dict[str, Any], refused: str
) -> None:
    PPOLearner(corridor.observation_space, corridor.action_space, SMALL).save(tmp_path)
    other = PPOConfig(**{**SMALL.to_dict(), **change, "learning_rate": 1e-2})
    learner = PPOLearner(corridor.observation_space, corridor.action_space, other)
    with pytest.raises(ConfigChanged, match=rf"option\(s\) {refused} cannot change") as error:
        learner.restore(tmp_path)
    assert "learning_rate" not in str(error.value).split("configured")[0]  # only warned of
    assert learner.config == other  # nothing of the saved state was taken


def test_restoring_with_other_options_warns_and_keeps_the_saved_ones(
    tmp_path: Path, corridor: Any, caplog: pytest.LogCaptureFixture
) -> None:
    PPOLearner(corridor.observation_space, corridor.action_space, SMALL).save(tmp_path)
    other = PPOConfig(**{**SMALL.to_dict(), "entropy_coef": 0.01})
    learner = PPOLearner(corridor.observation_space, corridor.action_space, other)
    with caplog.at_level("WARNING", logger="fedclient.learner.base"):
        learner.restore(tmp_path)
    assert learner.config == SMALL
    assert "entropy_coef = 0.01 (saved: 0.0)" in caplog.text


def test_same_seed_same_run(corridor: Any) -> None:
    runs = []
    for _ in range(2):
        learner = PPOLearner(corridor.observation_space, corridor.action_space, SMALL)
        runs.append([r.total_return for r in learner.train(corridor, episodes=8, seed=3)])
    assert runs[0] == runs[1]


def test_evaluation_changes_nothing(corridor: Any) -> None:
    learner = PPOLearner(corridor.observation_space, corridor.action_space, SMALL)
    learner.train(corridor, episodes=3, seed=0)
    before = learner.get_weights()
    generator = learner.agent.generator.get_state()
    learner.evaluate(corridor, 3)
    assert torch.equal(learner.agent.generator.get_state(), generator)
    for name, value in learner.get_weights().items():
        np.testing.assert_array_equal(value, before[name])


def test_config_values_are_checked() -> None:
    with pytest.raises(ValueError, match="gae_lambda"):
        PPOConfig(gae_lambda=1.5)
    with pytest.raises(ValueError, match="unknown option 'clip'"):
        PPOConfig.from_mapping({"clip": 0.1})
    assert PPOConfig.from_mapping(SMALL.to_dict()) == SMALL


# -- learning -------------------------------------------------------------------------------


def test_the_corridor_is_learnt(corridor: Any) -> None:
    learner = PPOLearner(corridor.observation_space, corridor.action_space, FAST)
    learner.train(corridor, episodes=60, seed=0)
    records = learner.evaluate(corridor, 3)
    assert success_rate(records) == 1.0 and records[0].steps == corridor.length - 1


@pytest.mark.slow
def test_short_cartpole_run_beats_random() -> None:
    """10,000 steps of the shipped defaults (seeds 0-2 evaluate at 180-500 here); a random
    policy scores about 22."""
    env = gym.make("CartPole-v1")
    learner = PPOLearner(env.observation_space, env.action_space, PPOConfig(seed=0))
    learner.train(env, steps=10_000, seed=0)
    trained = mean_return(learner.evaluate(env, 10, seed=1_000))
    env.close()
    assert trained > 120.0


def _corridor_spaces() -> tuple[spaces.Box, spaces.Discrete]:
    """The spaces of the ``corridor`` fixture's environment (5 cells, 2 actions)."""
    return spaces.Box(0.0, 1.0, shape=(5,), dtype=np.float32), spaces.Discrete(2)
