"""The Double-DQN learner: any Box-observation, Discrete-action Gymnasium environment.

Typical use::

    agent = DQNAgent.for_env(env, DQNConfig())       # or DQNConfig.paper()
    records = train(env, agent, episodes=200, on_episode=print)
    weights = agent.get_weights()                     # push to the federation server
    agent.set_weights(global_weights)                 # pull the global model
    save_checkpoint(agent, "state/robot1")            # survive a restart
    agent = load_checkpoint("state/robot1").agent

:class:`DQNLearner` puts it behind the learner protocol the federated loop drives
(``[learner] type = "ddqn"``, the default).
"""

from fedclient.learner.ddqn.agent import DQNAgent
from fedclient.learner.ddqn.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_exists,
    load_checkpoint,
    save_checkpoint,
)
from fedclient.learner.ddqn.config import DQNConfig, epsilon_at
from fedclient.learner.ddqn.learner import DQNLearner
from fedclient.learner.ddqn.loop import evaluate, train
from fedclient.learner.ddqn.network import QNetwork
from fedclient.learner.ddqn.replay import ReplayBatch, ReplayBuffer

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "DQNAgent",
    "DQNConfig",
    "DQNLearner",
    "QNetwork",
    "ReplayBatch",
    "ReplayBuffer",
    "checkpoint_exists",
    "epsilon_at",
    "evaluate",
    "load_checkpoint",
    "save_checkpoint",
    "train",
]
