"""The robot side of fedrl: tasks on top of robot bridges, learners, and the federated loop.

``fedclient.learner`` is the learner protocol and registry (the Double DQN in
``fedclient.learner.ddqn``); ``fedclient.federated`` the loop that joins a server, trains,
pushes and pulls; ``fedclient.task`` the navigation task (importing this package registers
``fedrl/Navigation-v0`` with Gymnasium); ``fedclient.cli`` the ``fedclient`` command.
"""

from fedclient import task as task  # registers fedrl/Navigation-v0
