"""Per-robot Q tables as one tensor, usable where a Q network would be."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn


class QTable(nn.Module):
    """Robot i's table ``Q_i(s, a)`` for every robot, stored as one ``[n, S, A]`` tensor.

    ``forward(observation [*B, n]) -> action values [*B, n, A]`` looks up each robot's row of its
    own table. The table is an ``nn.Parameter`` so the gradient-based loss works on it exactly as
    it would on a network; the exact tabular update (:class:`~dcm_torchrl.objectives.TabularQUpdate`)
    writes it in place under ``no_grad``. A neural Q network that maps ``[*B, n]`` states to
    ``[*B, n, A]`` values can take its place in :func:`q_value_module`.

    Args:
        n_agents: number of robots ``n``.
        n_states: local states per robot ``S``.
        n_actions: actions per robot ``A``.
        init: initial value of every entry (the paper starts from 0).
    """

    def __init__(self, n_agents: int, n_states: int, n_actions: int, init: float = 0.0):
        super().__init__()
        self.n_agents, self.n_states, self.n_actions = n_agents, n_states, n_actions
        self.table = nn.Parameter(
            torch.full((n_agents, n_states, n_actions), float(init))
        )  # [n, S, A]
        self.register_buffer("_agent_index", torch.arange(n_agents), persistent=False)  # [n]

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.n_agents:
            raise ValueError(
                f"observation's last dim must be n_agents={self.n_agents}, got shape {tuple(observation.shape)}"
            )
        return self.table[self._agent_index, observation]  # [*B, n, A]

    def extra_repr(self) -> str:
        return f"n_agents={self.n_agents}, n_states={self.n_states}, n_actions={self.n_actions}"


def q_value_module(
    q: nn.Module,
    observation_key=("agents", "observation"),
    action_value_key=("agents", "action_value"),
) -> TensorDictModule:
    """Wraps a Q table (or network) as a TensorDict module: observation -> action values."""
    return TensorDictModule(q, in_keys=[observation_key], out_keys=[action_value_key])
