"""Proximal Policy Optimisation: any Box-observation Gymnasium environment, Discrete or Box
actions (``[learner] type = "ppo"``).

Typical use::

    learner = PPOLearner(env.observation_space, env.action_space, PPOConfig())
    records = learner.train(env, steps=50_000)
    learner.evaluate(env, episodes=20)

Federated like the DDQN (``fedclient run``): a round is E local episodes of rollouts and
updates from the global weights; the update is the weights after them.
"""

from fedclient.learner.ppo.agent import ActionMap, PPOAgent
from fedclient.learner.ppo.config import PPOConfig
from fedclient.learner.ppo.learner import PPOLearner
from fedclient.learner.ppo.network import ActorCritic, ObservationNormalizer
from fedclient.learner.ppo.policy import GreedyPolicy
from fedclient.learner.ppo.rollout import Rollout, RolloutBatch, gae

__all__ = [
    "ActionMap",
    "ActorCritic",
    "GreedyPolicy",
    "ObservationNormalizer",
    "PPOAgent",
    "PPOConfig",
    "PPOLearner",
    "Rollout",
    "RolloutBatch",
    "gae",
]
