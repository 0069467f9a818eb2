"""Learning objectives: DCM-MultiQ targets, correlation matrices, the exact tabular step."""

from dcm_torchrl.objectives.correlation import CORRELATIONS, StaticCorrelation, make_correlation
from dcm_torchrl.objectives.multiq import WAITING_MODES, MultiQLoss, MultiRobotTDLoss, VDNLoss
from dcm_torchrl.objectives.tabular import TabularQUpdate

__all__ = [
    "CORRELATIONS",
    "MultiQLoss",
    "MultiRobotTDLoss",
    "VDNLoss",
    "StaticCorrelation",
    "TabularQUpdate",
    "WAITING_MODES",
    "make_correlation",
]
