"""Q-value modules and action selection."""

from dcm_torchrl.modules.exploration import (
    BoltzmannPolicy,
    EpsilonGreedyPolicy,
    Schedule,
    boltzmann_sample,
    greedy_random_ties,
)
from dcm_torchrl.modules.networks import OneHotMLP
from dcm_torchrl.modules.qtable import QTable, q_value_module

__all__ = [
    "BoltzmannPolicy",
    "EpsilonGreedyPolicy",
    "OneHotMLP",
    "QTable",
    "Schedule",
    "boltzmann_sample",
    "greedy_random_ties",
    "q_value_module",
]
