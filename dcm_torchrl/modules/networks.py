"""Q networks with the table's signature: local observations -> action values ``[*B, n, A]``.

Observations are the env's float features ``[*B, n, F]`` (``encoding="features"``) or its
state indices ``[*B, n]`` (``encoding="index"``, one-hot encoded here).

A network takes the place of a :class:`~dcm_torchrl.modules.QTable` in the same loss modules
(:class:`~dcm_torchrl.objectives.DCMLoss`, ``VDNLoss``) and behind the same learner seam
(:class:`~dcm_torchrl.learners.NeuralLearner`).
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictParams
from torch import nn
from torchrl.modules import MultiAgentMLP


class RobotMLP(nn.Module):
    """An MLP per robot (TorchRL's ``MultiAgentMLP``, decentralised): ``[*B, n, F] -> [*B, n, A]``.

    Decentralised because a robot acts on its own observation, as with the tables.
    ``share_params``: one network for all robots (parameter sharing) or one each.
    """

    def __init__(
        self,
        n_agents: int,
        n_inputs: int,
        n_actions: int,
        *,
        depth: int = 2,
        num_cells: int = 64,
        activation: type[nn.Module] = nn.ReLU,
        share_params: bool = True,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self.n_agents, self.n_inputs, self.n_actions = n_agents, n_inputs, n_actions
        self.mlp = MultiAgentMLP(
            n_agent_inputs=n_inputs,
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
        return self.mlp(observation)  # [*B, n, F] -> [*B, n, A]


class OneHotMLP(RobotMLP):
    """:class:`RobotMLP` over the one-hot state index ``[*B, n]`` (``n_inputs`` = states).

    One-hot inputs make the network able to represent any table (it is a table when it has no
    hidden layer), so it learns what the table learns, with generalisation left to the hidden
    layers.
    """

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = nn.functional.one_hot(observation.long(), self.n_inputs).float()  # [*B, n, S]
        return self.mlp(x)  # [*B, n, A]


class RunStack(nn.Module):
    """``R`` independent copies of a network as one module: ``[R, *B, n, ...] -> [R, *B, n, A]``.

    Why: ``runs=R`` trains R networks in one process. Their parameters are stacked (leading
    dimension ``R``, one ``TensorDictParams``) and one ``torch.vmap`` evaluates them all, the
    mechanism TorchRL's own ``MultiAgentMLP`` uses for per-agent parameters. Run ``r`` computes
    with exactly its own parameters, so a gradient of the sum of the runs' losses is each run's
    own gradient and an element-wise optimiser (Adam) keeps the runs apart. For
    :class:`RobotMLP` a run in the stack gives the bits of the network alone where the BLAS
    computes a batched matrix product as each product alone, and agrees to float32 rounding
    where it does not (MKL picks kernels by CPU model; tested both ways).

    Args:
        networks: the ``R`` networks, of one architecture (e.g. each built under its run's seed).
    """

    def __init__(self, networks: list[nn.Module]):
        super().__init__()
        self.n_runs = len(networks)
        self.params = TensorDictParams(
            torch.stack([TensorDict.from_module(net) for net in networks]).clone()
        )
        template = copy.deepcopy(networks[0])
        TensorDict.from_module(template).data.to("meta").to_module(template)
        self._template = [template]  # a list: not a submodule, so its meta tensors stay unseen

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        template = self._template[0]

        def one_run(params, x):
            with params.to_module(template):
                return template(x)

        return torch.vmap(one_run, (0, 0))(self.params, observation)  # [R, *B, n, A]

    def run_state_dict(self, run: int) -> dict[str, torch.Tensor]:
        """Run ``run``'s parameters under the single network's ``state_dict`` names."""
        flat = self.params.data[run].flatten_keys(".")
        return {k: v.detach().clone() for k, v in flat.items()}
