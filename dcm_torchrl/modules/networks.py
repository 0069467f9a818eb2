"""Q networks with the table's signature: local states ``[*B, n]`` -> action values ``[*B, n, A]``.

A network takes the place of a :class:`~dcm_torchrl.modules.QTable` in the same loss modules
(:class:`~dcm_torchrl.objectives.DCMLoss`, ``VDNLoss``) and behind the same learner seam
(:class:`~dcm_torchrl.learners.NeuralLearner`).
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MultiAgentMLP


class OneHotMLP(nn.Module):
    """An MLP per robot (TorchRL's ``MultiAgentMLP``, decentralised) over the one-hot state index.

    One-hot inputs make the network able to represent any table (it is a table when it has no
    hidden layer), so it learns what the table learns, with generalisation left to the hidden
    layers. ``share_params``: one network for all robots (parameter sharing) or one each.
    """

    def __init__(
        self,
        n_agents: int,
        n_states: int,
        n_actions: int,
        *,
        depth: int = 2,
        num_cells: int = 64,
        activation: type[nn.Module] = nn.ReLU,
        share_params: bool = True,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self.n_agents, self.n_states, self.n_actions = n_agents, n_states, n_actions
        self.mlp = MultiAgentMLP(
            n_agent_inputs=n_states,
            n_agent_outputs=n_actions,
            n_agents=n_agents,
            centralized=False,
            share_params=share_params,
            depth=depth,
            num_cells=num_cells,
            activation_class=activation,
            device=device,
        )

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = nn.functional.one_hot(observation.long(), self.n_states).float()  # [*B, n, S]
        return self.mlp(x)  # [*B, n, A]
