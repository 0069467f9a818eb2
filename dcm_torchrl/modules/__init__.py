"""Q-value modules and action selection."""

from dcm_torchrl.modules.exploration import BoltzmannPolicy, EpsilonGreedyPolicy, boltzmann_sample
from dcm_torchrl.modules.qtable import QTable, q_value_module

__all__ = ["BoltzmannPolicy", "EpsilonGreedyPolicy", "QTable", "boltzmann_sample", "q_value_module"]
