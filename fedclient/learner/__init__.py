"""The robot's learners: the protocol the federated loop drives, and where learners are found.

* :class:`Learner` (``fedclient.learner.base``): get and set weights as named arrays, train for a
  budget, evaluate, save and restore, report metrics; :class:`ProximalLearner` adds FedProx.
* :func:`make_learner` / :func:`learner_config` (``fedclient.learner.registry``): a learner by
  name, ``[learner] type = "ddqn"`` by default; others register through the ``fedrl.learners``
  entry-point group.
* :func:`fedclient.learner.episodes.play`: the episode loop any learner may use.
* ``fedclient.learner.ddqn``: the paper's Double DQN (imported only when chosen: torch).
"""

from fedclient.learner.base import (
    EpisodeCallback,
    EpisodeRecord,
    Learner,
    LearnerType,
    ProximalLearner,
    Weights,
    mean_return,
    success_rate,
)
from fedclient.learner.registry import (
    DEFAULT_LEARNER,
    ENTRY_POINT_GROUP,
    learner_class,
    learner_config,
    make_learner,
    registered_learners,
)

__all__ = [
    "DEFAULT_LEARNER",
    "ENTRY_POINT_GROUP",
    "EpisodeCallback",
    "EpisodeRecord",
    "Learner",
    "LearnerType",
    "ProximalLearner",
    "Weights",
    "learner_class",
    "learner_config",
    "make_learner",
    "mean_return",
    "registered_learners",
    "success_rate",
]
