"""Q-value modules and action selection."""

from dcm_torchrl.modules.exploration import (
    BoltzmannPolicy,
    EpsilonGreedyPolicy,
    Schedule,
    boltzmann_sample,
    greedy_random_ties,
)
from dcm_torchrl.modules.networks import OneHotMLP, RobotMLP, RunStack
from dcm_torchrl.modules.qtable import QTable, q_value_module

__all__ = [
    "BoltzmannPolicy",
    "EpsilonGreedyPolicy",
    "OneHotMLP",
    "QTable",
    "RobotMLP",
    "RunStack",
    "Schedule",
    "boltzmann_sample",
    "greedy_random_ties",
    "q_value_module",
]
