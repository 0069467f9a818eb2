"""Learning objectives: DCM-MultiQ and VDN targets, correlation matrices, the exact tabular step."""

from dcm_torchrl.objectives.common import WAITING_MODES, MultiRobotTDLoss
from dcm_torchrl.objectives.correlation import (
    CORRELATIONS,
    NeighborCorrelation,
    StaticCorrelation,
    make_correlation,
    mix,
    register_correlation,
)
from dcm_torchrl.objectives.dcm import DCMLoss, MultiQLoss
from dcm_torchrl.objectives.tabular import TabularQUpdate
from dcm_torchrl.objectives.vdn import VDN_STEPS, VDNLoss, vdn_entry_rate

__all__ = [
    "CORRELATIONS",
    "DCMLoss",
    "MultiQLoss",
    "MultiRobotTDLoss",
    "NeighborCorrelation",
    "StaticCorrelation",
    "TabularQUpdate",
    "VDNLoss",
    "VDN_STEPS",
    "WAITING_MODES",
    "make_correlation",
    "mix",
    "register_correlation",
    "vdn_entry_rate",
]
