"""Per-robot Q tables as one tensor, usable where a Q network would be."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from dcm_torchrl.ops import take_rows


class QTable(nn.Module):
    """Robot i's table ``Q_i(s, a)`` for every robot, stored as one ``[n, S, A]`` tensor.

    ``forward(observation [*B, n]) -> action values [*B, n, A]`` looks up each robot's row of its
    own table. The table is an ``nn.Parameter`` so the gradient-based loss works on it exactly as
    it would on a network; the exact tabular update (:class:`~dcm_torchrl.objectives.TabularQUpdate`)
    writes it in place under ``no_grad``. A neural Q network that maps ``[*B, n]`` states to
    ``[*B, n, A]`` values can take its place in :func:`q_value_module`.

    **Independent runs**: with ``n_runs=R`` the table is ``[R, n, S, A]``, one learner per run,
    and the leading batch dim of an observation is ``R`` blocks of ``B / R`` environments
    (run-major), block ``r`` looking up run ``r``'s tables. ``n_runs=None`` (the default) is the
    shared learner ``[n, S, A]``, which behaves as ``R = 1``.

    Args:
        n_agents: number of robots ``n``.
        n_states: local states per robot ``S``.
        n_actions: actions per robot ``A``.
        init: initial value of every entry (the paper starts from 0).
        n_runs: number of independent runs ``R``, or None for one shared ``[n, S, A]`` table.
        dtype: the table's dtype (default: torch's default dtype; the theory checks use float64).
    """

    def __init__(
        self,
        n_agents: int,
        n_states: int,
        n_actions: int,
        init: float = 0.0,
        n_runs: int | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        self.n_agents, self.n_states, self.n_actions = n_agents, n_states, n_actions
        self.n_runs = 1 if n_runs is None else int(n_runs)
        shape = (
            (n_agents, n_states, n_actions)
            if n_runs is None
            else (n_runs, n_agents, n_states, n_actions)
        )
        self.table = nn.Parameter(torch.full(shape, float(init), dtype=dtype))  # [(R,) n, S, A]
        # First flat row of (run r, robot i): (r * n + i) * S, as [R, 1, n].
        base = torch.arange(self.n_runs * n_agents).view(self.n_runs, 1, n_agents) * n_states
        self.register_buffer("_row_base", base, persistent=False)  # [R, 1, n]

    def rows(self, observation: torch.Tensor) -> torch.Tensor:
        """Row of each ``(run, robot, state)`` in the ``[R * n * S, A]`` view, ``[B, n]``.

        ``observation`` is ``[B, n]`` with ``B`` a multiple of ``n_runs`` (run-major).
        """
        if observation.shape[-1] != self.n_agents:
            raise ValueError(
                f"observation's last dim must be n_agents={self.n_agents}, "
                f"got shape {tuple(observation.shape)}"
            )
        flat = observation.reshape(self.n_runs, -1, self.n_agents)  # [R, E, n]
        return (flat + self._row_base).view(observation.shape)  # [*B, n]

    def has_fewer_rows_than(self, rows: torch.Tensor) -> bool:
        """Whether the table has fewer rows than ``rows`` (samples' rows, any shape) names:
        then work that depends only on a row's values (a policy's weights, ``max_a Q``) is
        cheaper done once per table row and gathered than once per sample."""
        return self.n_runs * self.n_agents * self.n_states < rows.numel()

    def flat_rows(self) -> torch.Tensor:
        """The table as ``[R * n * S, A]`` (a view)."""
        return self.table.view(-1, self.n_actions)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return take_rows(self.flat_rows(), self.rows(observation))  # [*B, n, A]

    def run_tables(self) -> torch.Tensor:
        """The table as ``[R, n, S, A]`` (a view), whatever ``n_runs``."""
        return self.table.view(self.n_runs, self.n_agents, self.n_states, self.n_actions)

    def extra_repr(self) -> str:
        runs = f", n_runs={self.n_runs}" if self.table.ndim == 4 else ""
        return (
            f"n_agents={self.n_agents}, n_states={self.n_states}, n_actions={self.n_actions}{runs}"
        )


def q_value_module(
    q: nn.Module,
    observation_key=("agents", "observation"),
    action_value_key=("agents", "action_value"),
) -> TensorDictModule:
    """Wraps a Q table (or network) as a TensorDict module: observation -> action values."""
    return TensorDictModule(q, in_keys=[observation_key], out_keys=[action_value_key])
