"""What every per-robot TD loss shares: keys, waiting robots, the loss reduction.

For a joint transition of ``n`` robots, robot i's TD error is ``delta_i = y_i - Q_i(s_i, a_i)``;
the algorithms differ only in the target ``y_i`` (:mod:`~dcm_torchrl.objectives.dcm`,
:mod:`~dcm_torchrl.objectives.vdn`). ``forward`` returns the semi-gradient loss ``0.5 * delta^2``
for gradient-based approximators; :class:`~dcm_torchrl.objectives.tabular.TabularQUpdate` applies
the exact tabular step ``Q <- Q + alpha * delta`` = ``(1 - alpha) Q + alpha y`` from the same
:meth:`~MultiRobotTDLoss.td_error`.

Robots that wait (hold the target, or wait at the box) take no part in a step. The paper does not
say how they enter the update, and the choice decides whether DCM learns at all, so it is explicit:

- ``"frozen"``: waiting robots are not updated; their ``V_j(s'_j)`` (the value of their own
  waiting state, never trained, so 0) still counts in the ``1/n`` mix.
- ``"excluded"``: as frozen, but waiting robots are left out of the mix: each row of ``f`` is
  renormalised over the robots that acted in this step.
- ``"learn"``: waiting robots are updated like the others, with ``waiting_reward`` (default -1)
  as their reward, so their waiting state acquires a value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

WAITING_MODES = ("frozen", "excluded", "learn")


class MultiRobotTDLoss(LossModule):
    """What every per-robot TD loss shares: keys, waiting robots, the loss reduction.

    Subclasses implement :meth:`td_error`, the formula that tells the algorithms apart; the
    tabular step (:class:`~dcm_torchrl.objectives.TabularQUpdate`) and :meth:`forward` use it
    unchanged.

    Args:
        q_network: maps local states ``[*B, n]`` to action values ``[*B, n, A]``
            (a :class:`~dcm_torchrl.modules.QTable`, or a network with the same signature).
        gamma: discount factor in ``[0, 1)``.
        waiting: how waiting robots take part, one of ``"frozen"``, ``"excluded"``, ``"learn"``.
        waiting_reward: the reward of a waiting robot under ``waiting="learn"``.
        delay_value: bootstrap on target parameters (a network learner), kept as TorchRL's
            ``target_q_network_params`` and moved by ``SoftUpdate`` / ``HardUpdate``.
        double_q: with ``delay_value``, the target network evaluates the online network's
            greedy next action.

    The values are not checked here: they come validated from the algorithm's config dataclass
    (:mod:`dcm_torchrl.config`), the one place that says what is allowed.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; rename them with ``set_keys``.

        Attributes:
            observation: local observations, ``[B, n]`` indices or ``[B, n, F]`` features (also read
                under ``"next"``).
            action: actions taken ``[B, n]``.
            reward: rewards ``[B, n, 1]``, read under ``"next"``.
            waiting: robots that took no part in the step ``[B, n]`` (read at the current step).
            terminated: episode termination ``[B, 1]``, read under ``"next"``.
            position: robot positions ``[B, n, 2]`` for dynamic correlation matrices,
                read under ``"next"`` if present.
        """

        observation: NestedKey = ("agents", "observation")
        action: NestedKey = ("agents", "action")
        reward: NestedKey = ("agents", "reward")
        waiting: NestedKey = ("agents", "waiting")
        terminated: NestedKey = "terminated"
        position: NestedKey = ("agents", "position")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: Whether :meth:`td_error` reads ``next_q`` only through ``next_q.amax(-1)`` (``V_j``).
    #: The exact tabular step then passes the values themselves as ``[B, n, 1]``, one max per
    #: table row instead of one per sample (much less work when the batch has more samples
    #: than the table has rows). A formula that reads the whole row (an expected-SARSA target)
    #: leaves it False and gets ``[B, n, A]``; so must a subclass of DCMLoss or VDNLoss
    #: (which set it True) whose own ``td_error`` reads the whole row.
    bootstraps_on_max: bool = False
    q_network: nn.Module
    q_network_params: TensorDictParams  # with delay_value (convert_to_functional)
    target_q_network_params: TensorDictParams

    def __init__(
        self,
        q_network: nn.Module,
        *,
        gamma: float,
        waiting: str = "frozen",
        waiting_reward: float = -1.0,
        delay_value: bool = False,
        double_q: bool = False,
    ):
        super().__init__()
        self.delay_value = bool(delay_value)
        self.double_q = bool(double_q)
        if self.delay_value:
            # TorchRL's own mechanism: the parameters become `q_network_params`, a detached copy
            # `target_q_network_params` (moved only by a SoftUpdate / HardUpdate on this loss).
            self.convert_to_functional(q_network, "q_network", create_target_params=True)
        else:
            self.q_network = q_network
        self.gamma = float(gamma)  # or a grid's per-row values [B, 1] (dcm_torchrl.grid)
        self.waiting = waiting
        self.waiting_reward = float(waiting_reward)

    @property
    def functional(self) -> bool:
        return self.delay_value

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def reads_positions(self) -> bool:
        """Whether :meth:`td_error` reads ``next_position``; a formula that does not say may
        (a subclass that never does says False, and the trainer's env then computes no
        coordinates for it)."""
        return True

    # ------------------------------------------------------------------ the formula
    def _waiting_rules(self, reward: torch.Tensor, waiting: torch.Tensor):
        """``(reward, acting, update)`` after applying the waiting mode, all ``[B, n]``."""
        acting = ~waiting
        if self.waiting == "learn":
            return (
                torch.where(waiting, self.waiting_reward, reward),
                acting,
                torch.ones_like(acting),
            )
        return reward, acting, acting

    def td_error(
        self,
        q_taken: torch.Tensor,
        next_q: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor,
        waiting: torch.Tensor,
        next_position: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """TD errors and which robots are updated.

        Args:
            q_taken: ``Q_i(s_i, a_i)`` ``[B, n]``.
            next_q: ``Q_j(s'_j, .)`` ``[B, n, A]`` (treated as a constant); ``[B, n, 1]``
                holding ``V_j(s'_j)`` where :attr:`bootstraps_on_max` says the formula needs
                no more.
            reward: ``R_i`` ``[B, n]``.
            terminated: ``[B]`` bool.
            waiting: robots that took no part in the step ``[B, n]`` bool.
            next_position: ``[B, n, 2]``, for dynamic correlation matrices.

        Returns:
            ``(delta [B, n], update_mask [B, n] bool)``.
        """
        raise NotImplementedError

    # ------------------------------------------------------------------ LossModule contract
    def next_action_values(self, next_observation: torch.Tensor) -> torch.Tensor:
        """``Q'_j(s'_j, .)`` ``[B, n, A]``, the values the target bootstraps on (no gradient).

        The network itself; with ``delay_value`` its target parameters; with ``double_q`` too,
        the target's values everywhere but at the online network's greedy action, so that the
        target's ``max`` is ``Q'(s', argmax_a Q(s', a))`` (van Hasselt et al., 2016).
        """
        with torch.no_grad():
            if not self.delay_value:
                return self.q_network(next_observation)
            with self.target_q_network_params.to_module(self.q_network):
                target = self.q_network(next_observation)  # [B, n, A]
            if not self.double_q:
                return target
            online = self.q_network(next_observation)  # [B, n, A]
            greedy = online.argmax(-1, keepdim=True)  # [B, n, 1]
            chosen = torch.full_like(target, -torch.inf).scatter(-1, greedy, 0.0)
            return target + chosen  # -inf except at the online greedy action

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_value``: half the mean squared TD error over the robots that learn, per run,
        summed over runs.

        A batch ``[B]`` is one run; a batch ``[R, B]`` (``R`` networks stacked, see
        :class:`~dcm_torchrl.modules.RunStack`) holds R runs, each reduced on its own, so that
        each run's gradient is the one it would have alone.
        """
        keys = self.tensor_keys
        observation = tensordict.get(keys.observation)  # [*R, B, n] indices or [*R, B, n, F]
        action = tensordict.get(keys.action)  # [*R, B, n]
        lead = action.shape[:-1]  # [*R, B]

        def flat(x):  # [*R, B, ...] -> [R B, ...]: the TD formulas see one batch
            return None if x is None else x.reshape(-1, *x.shape[len(lead) :])

        q = self.q_network(observation)  # [*R, B, n, A]
        q_taken = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)  # [*R, B, n]
        next_q = self.next_action_values(tensordict.get(("next", keys.observation)))
        delta, update = self.td_error(
            flat(q_taken),
            flat(next_q),  # [R B, n, A]
            flat(tensordict.get(("next", keys.reward)).squeeze(-1)),
            tensordict.get(("next", keys.terminated)).reshape(-1),
            flat(tensordict.get(keys.waiting)),
            flat(tensordict.get(("next", keys.position), None)),
        )  # [R B, n] each
        runs = lead[:-1].numel()
        mask = update.to(delta.dtype).view(runs, -1)  # [R, B n]
        squares = (delta.pow(2).view(runs, -1) * mask).sum(-1)  # [R]
        loss = 0.5 * (squares / mask.sum(-1).clamp_min(1.0)).sum()
        return TensorDict(
            {"loss_value": loss, "td_error": delta.detach().view(*lead, -1)}, batch_size=[]
        )
