"""The seam between the training loop and what learns: a :class:`Learner`.

The trainer, the metrics and the evaluation use a learner through these methods and nothing
else: the exploration :attr:`~Learner.policy`, :meth:`~Learner.action_values` for observations,
:meth:`~Learner.update` on a batch of transitions (a TensorDict with the loss module's keys, as
the env writes them and a TorchRL collector or replay buffer returns them, or the env's lean
:class:`~dcm_torchrl.transition.Transition`), :meth:`~Learner.finite_runs` for the divergence
check and :meth:`~Learner.run_state` for what a run directory keeps. A learner is an
``nn.Module``, so its ``state_dict`` holds everything it learnt.

:class:`TabularLearner` is the exact batched tabular step of the paper (eq. 2, see
:mod:`dcm_torchrl.objectives.tabular`); a learner with a network and an optimiser fits the same
methods.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from dcm_torchrl.modules import QTable
from dcm_torchrl.modules.exploration import _ActionSelector
from dcm_torchrl.objectives import MultiRobotTDLoss, TabularQUpdate
from dcm_torchrl.transition import Transition


def transition_from_tensordict(batch: TensorDictBase, keys) -> Transition:
    """A batch ``[B]`` of joint transitions in TorchRL's layout as the lean :class:`Transition`.

    ``keys``: a loss module's ``tensor_keys`` (observation, action, waiting, reward, terminated,
    position; ``("next", ...)`` where the loss reads them there). ``truncated`` is read if
    present (it changes nothing in the update; the metrics count it).
    """
    B = batch.batch_size[0]
    nxt = batch.get("next")
    terminated = nxt.get(keys.terminated).reshape(B)
    truncated = nxt.get("truncated", None)
    return Transition(
        observation=batch.get(keys.observation),  # [B, n]
        waiting=batch.get(keys.waiting),  # [B, n]
        action=batch.get(keys.action),  # [B, n]
        reward=nxt.get(keys.reward).squeeze(-1),  # [B, n]
        next_observation=nxt.get(keys.observation),  # [B, n]
        next_waiting=nxt.get(keys.waiting),  # [B, n]
        terminated=terminated,  # [B]
        truncated=torch.zeros_like(terminated) if truncated is None else truncated.reshape(B),
        next_position=nxt.get(keys.position, None),  # [B, n, 2] (dynamic correlations)
    )


class Learner(nn.Module):
    """What the training loop needs of a learner (see the module docstring)."""

    policy: _ActionSelector

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        """``Q_i(s_i, .)`` ``[B, n, A]`` for local states ``[B, n]``."""
        raise NotImplementedError

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        """Learns from one batched joint step (the lean path: no TensorDict).

        Returns diagnostics as tensors (no host sync): ``dq [B, n]``, the change of each
        sample's value, and ``share [B, n]``, its weight in per-entry statistics.
        """
        raise NotImplementedError

    def update(self, batch: TensorDictBase | Transition) -> dict[str, torch.Tensor]:
        """:meth:`step` on a TensorDict with the loss module's keys (or a :class:`Transition`)."""
        if not isinstance(batch, Transition):
            batch = transition_from_tensordict(batch, self.loss_keys())
        return self.step(batch)

    def loss_keys(self):
        """The TensorDict keys :meth:`update` reads (the loss module's ``tensor_keys``)."""
        raise NotImplementedError

    def finite_runs(self) -> torch.Tensor:
        """``[R]`` bool: whether each independent run's learnt values are all finite."""
        raise NotImplementedError

    def run_state(self, run: int | None = None) -> dict:
        """What a run directory keeps of run ``run`` (None: all runs together)."""
        raise NotImplementedError


class NoUpdate:
    """The update of a fixed policy: changes nothing, reports no updated entries."""

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        zeros = torch.zeros_like(t.reward)  # [B, n]
        return {"dq": zeros, "share": zeros}


class TabularLearner(Learner):
    """Per-robot Q tables updated by the exact batched tabular step.

    Args:
        q_table: the ``[(R,) n, S, A]`` tables.
        loss: the TD formula (:class:`~dcm_torchrl.objectives.DCMLoss`, ``VDNLoss``), whose
            ``q_network`` is ``q_table``; None for a fixed policy.
        update: the exact step (:class:`~dcm_torchrl.objectives.TabularQUpdate`), or
            :class:`NoUpdate` for a fixed policy (the env's hand-coded reference).
        policy: the exploration policy (Boltzmann or epsilon-greedy).
    """

    def __init__(
        self,
        q_table: QTable,
        loss: MultiRobotTDLoss | None,
        update: TabularQUpdate | NoUpdate,
        policy: _ActionSelector,
    ):
        super().__init__()
        self.q_table = q_table
        self.loss = loss
        self.update_rule = update
        self.policy = policy

    def action_values(self, observation: torch.Tensor) -> torch.Tensor:
        return self.q_table(observation)  # [B, n, A]

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        return self.update_rule.step(t)

    def loss_keys(self):
        if self.loss is None:
            raise ValueError("a fixed policy (algo=reference) has no loss keys and learns nothing")
        return self.loss.tensor_keys

    def finite_runs(self) -> torch.Tensor:
        tables = self.q_table.run_tables().detach()  # [R, n, S, A]
        # The sum of a run's table is finite iff every entry is (NaN and inf propagate), unless
        # it overflows: that needs entries of about 3e38 / table size (1e34 for the moving
        # target's 8 robots), a divergence in any case. One pass, no mask.
        return tables.flatten(start_dim=1).sum(-1).isfinite()  # [R]

    def run_state(self, run: int | None = None) -> dict:
        """A ``QTable`` state dict: ``[n, S, A]`` for one run, ``[R, n, S, A]`` for all."""
        if self.q_table.n_runs == 1 and self.q_table.table.dim() == 3:
            return self.q_table.state_dict()
        tables = self.q_table.run_tables()
        return {"table": (tables if run is None else tables[run]).detach().clone()}
