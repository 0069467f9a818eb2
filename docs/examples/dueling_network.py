"""A network of your own behind ``q=``: a dueling Q network (docs/neural.md, "Adding a network").

One module, one config dataclass, one registration, and one YAML file
(``docs/examples/conf/q/dueling.yaml``). Train with it from a script that imports this module
before it hands over to train.py's entry point::

    python docs/examples/train_with_dueling.py q=dueling robots=2 \\
        hydra.searchpath=[file://$PWD/docs/examples/conf]

``tests/test_learners.py`` runs this example.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dcm_torchrl.checks import check
from dcm_torchrl.compose import register_q_function
from dcm_torchrl.config import NeuralQConfig


class DuelingQNetwork(nn.Module):
    """``Q(o, a) = V(o) + A(o, a) - mean_a A(o, a)`` over a robot's features, shared by robots.

    Maps the env's features ``[*B, n, F]`` (``env.encoding=features``, the default for a network)
    to ``[*B, n, A]``, the signature every Q function has; on box pushing the features include
    the robot's local wall view (docs/environments.md).
    """

    def __init__(self, n_features: int, n_actions: int, hidden: int):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(n_features, hidden), nn.ReLU())
        self.value = nn.Linear(hidden, 1)
        self.advantage = nn.Linear(hidden, n_actions)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        h = self.body(observation)  # [*B, n, hidden]
        advantage = self.advantage(h)  # [*B, n, A]
        return self.value(h) + advantage - advantage.mean(-1, keepdim=True)  # [*B, n, A]


@dataclass
class DuelingQConfig(NeuralQConfig):
    """``q=dueling``: how it learns comes from NeuralQConfig; its shape is one field."""

    name: str = "dueling"
    hidden: int = 64  # units of the shared hidden layer

    def __post_init__(self):
        super().__post_init__()
        check(self.hidden >= 1, f"q.hidden={self.hidden} is not allowed; it must be >= 1")


register_q_function(
    "dueling",
    DuelingQConfig,
    lambda q, env: DuelingQNetwork(env.n_features, env.n_actions, q.hidden).to(env.device),
)
