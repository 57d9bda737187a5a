"""The robot's learner: Double DQN over any Box-observation, Discrete-action Gymnasium env.

Typical use::

    agent = DQNAgent.for_env(env, DQNConfig())       # or DQNConfig.paper()
    records = train(env, agent, episodes=200, on_episode=print)
    weights = agent.get_weights()                     # push to the federation server
    agent.set_weights(global_weights)                 # pull the global model
    save_checkpoint(agent, "state/robot1")            # survive a restart
    agent = load_checkpoint("state/robot1").agent
"""

from fedclient.learner.agent import DQNAgent, Weights
from fedclient.learner.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_exists,
    load_checkpoint,
    save_checkpoint,
)
from fedclient.learner.config import DQNConfig, epsilon_at
from fedclient.learner.loop import EpisodeRecord, evaluate, mean_return, success_rate, train
from fedclient.learner.network import QNetwork
from fedclient.learner.replay import ReplayBatch, ReplayBuffer

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "DQNAgent",
    "DQNConfig",
    "EpisodeRecord",
    "QNetwork",
    "ReplayBatch",
    "ReplayBuffer",
    "Weights",
    "checkpoint_exists",
    "epsilon_at",
    "evaluate",
    "load_checkpoint",
    "mean_return",
    "save_checkpoint",
    "success_rate",
    "train",
]
