"""The robot side of fedrl: tasks on top of robot bridges, and the Double-DQN learner."""

from fedclient import task as task  # registers fedrl/Navigation-v0
