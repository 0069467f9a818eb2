"""Per-robot TD objectives as TorchRL ``LossModule``s: DCM-MultiQ (paper eq. 2-3) and VDN.

For a joint transition of ``n`` robots, robot i's target is

    V_j     = max_a Q_j(s'_j, a)                                   # [B, n]
    y_i     = R_i + gamma * (1 - terminated) * sum_j f(i, j) V_j   # [B, n]
    delta_i = y_i - Q_i(s_i, a_i)                                  # TD error, [B, n]

with ``f`` the correlation matrix (uniform ``1/n`` in the paper; ``f = I`` is independent
Q-learning). ``forward`` returns the semi-gradient loss ``0.5 * delta^2`` for gradient-based
approximators; :class:`~dcm_torchrl.objectives.tabular.TabularQUpdate` applies the exact tabular
step ``Q <- Q + alpha * delta`` = ``(1 - alpha) Q + alpha y`` from the same :meth:`td_error`.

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
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from dcm_torchrl.objectives.correlation import mix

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
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; rename them with ``set_keys``.

        Attributes:
            observation: local state indices ``[B, n]`` (also read under ``"next"``).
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

    def __init__(
        self,
        q_network: nn.Module,
        *,
        gamma: float,
        waiting: str = "frozen",
        waiting_reward: float = -1.0,
    ):
        super().__init__()
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma}")
        if waiting not in WAITING_MODES:
            raise ValueError(f"waiting must be one of {WAITING_MODES}, got {waiting!r}")
        self.q_network = q_network
        self.gamma = float(gamma)
        self.waiting = waiting
        self.waiting_reward = float(waiting_reward)

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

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
            next_q: ``Q_j(s'_j, .)`` ``[B, n, A]`` (treated as a constant).
            reward: ``R_i`` ``[B, n]``.
            terminated: ``[B]`` bool.
            waiting: robots that took no part in the step ``[B, n]`` bool.
            next_position: ``[B, n, 2]``, for dynamic correlation matrices.

        Returns:
            ``(delta [B, n], update_mask [B, n] bool)``.
        """
        raise NotImplementedError

    # ------------------------------------------------------------------ LossModule contract
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        observation = tensordict.get(keys.observation)  # [B, n]
        action = tensordict.get(keys.action)  # [B, n]
        q = self.q_network(observation)  # [B, n, A]
        q_taken = q.gather(-1, action.unsqueeze(-1)).squeeze(-1)  # [B, n]
        with torch.no_grad():
            next_q = self.q_network(tensordict.get(("next", keys.observation)))  # [B, n, A]
        delta, update = self.td_error(
            q_taken,
            next_q,
            tensordict.get(("next", keys.reward)).squeeze(-1),
            tensordict.get(("next", keys.terminated)).reshape(observation.shape[:-1]),
            tensordict.get(keys.waiting),
            tensordict.get(("next", keys.position), None),
        )
        mask = update.to(delta.dtype)
        loss = 0.5 * (delta.pow(2) * mask).sum() / mask.sum().clamp_min(1.0)
        return TensorDict({"loss_value": loss, "td_error": delta.detach()}, batch_size=[])


class MultiQLoss(MultiRobotTDLoss):
    """DCM-MultiQ (and, with ``f = I``, independent Q-learning) over per-robot Q values.

    ``y_i = R_i + gamma * (1 - terminated) * sum_j f(i, j) V_j(s'_j)``, ``delta_i = y_i - Q_i``.

    Args:
        q_network: maps local states ``[*B, n]`` to action values ``[*B, n, A]``.
        correlation: module returning ``f`` as ``[n, n]`` or ``[B, n, n]`` from positions;
            a ``mix(x, position)`` method, if it has one, computes ``sum_j f(i, j) x_j``
            without the matrix (see :mod:`dcm_torchrl.objectives.correlation`).
        gamma, waiting, waiting_reward: see :class:`MultiRobotTDLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dcm_torchrl.modules import QTable
        >>> from dcm_torchrl.objectives.correlation import StaticCorrelation, uniform
        >>> loss = MultiQLoss(QTable(2, 5, 4), StaticCorrelation(uniform(2)), gamma=0.9)
        >>> td = TensorDict({
        ...     ("agents", "observation"): torch.tensor([[0, 1]]),
        ...     ("agents", "action"): torch.tensor([[2, 3]]),
        ...     ("agents", "waiting"): torch.zeros(1, 2, dtype=torch.bool),
        ...     ("next", "agents", "observation"): torch.tensor([[1, 2]]),
        ...     ("next", "agents", "reward"): torch.tensor([[[-1.0], [179.0]]]),
        ...     ("next", "agents", "waiting"): torch.tensor([[False, True]]),
        ...     ("next", "terminated"): torch.zeros(1, 1, dtype=torch.bool),
        ... }, batch_size=[1])
        >>> loss(td)["loss_value"]
        tensor(8010.5000, grad_fn=<DivBackward0>)
    """

    def __init__(self, q_network: nn.Module, correlation: nn.Module, **kwargs):
        super().__init__(q_network, **kwargs)
        self.correlation = correlation

    def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
        reward, acting, update = self._waiting_rules(reward, waiting)
        next_value = next_q.detach().amax(-1)  # V_j(s'_j), [B, n]
        f = self.correlation
        if self.waiting == "excluded":  # each row of f renormalised over the acting robots
            weight = acting.to(next_value.dtype)  # [B, n]
            tiny = torch.finfo(weight.dtype).tiny
            mixed = mix(f, weight * next_value, next_position)
            mixed = mixed / mix(f, weight, next_position).clamp_min(tiny)
        else:
            mixed = mix(f, next_value, next_position)  # sum_j f(i,j) V_j, [B, n]
        not_done = (~terminated).unsqueeze(-1).to(reward.dtype)  # [B, 1]
        target = reward + self.gamma * not_done * mixed  # y_i, [B, n]
        return target - q_taken, update


class VDNLoss(MultiRobotTDLoss):
    """Value decomposition (Sunehag et al., 2018): ``Q_tot = sum_i Q_i(s_i, a_i)``.

    One TD error for the team, shared by every robot:

        delta = sum_i R_i + gamma * (1 - terminated) * sum_j V_j(s'_j) - sum_j Q_j(s_j, a_j)

    Under ``waiting="excluded"`` the waiting robots are left out of both sums; under ``frozen``
    they stay in (their waiting-state values are 0) but are not updated.

    The gradient of ``0.5 * delta^2`` moves every ``Q_j`` by the same ``delta``; in the tabular
    step each robot's entry moves by ``alpha * delta``, so ``Q_tot`` moves by ``n * alpha * delta``
    (see ``VDNConfig.step`` for the stable default).
    """

    def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
        reward, acting, update = self._waiting_rules(reward, waiting)
        member = acting.to(reward.dtype) if self.waiting == "excluded" else torch.ones_like(reward)
        next_value = next_q.detach().amax(-1)  # V_j(s'_j), [B, n]
        not_done = (~terminated).to(reward.dtype)  # [B]
        delta = (
            (reward * member).sum(-1)
            + self.gamma * not_done * (next_value * member).sum(-1)
            - (q_taken * member).sum(-1)
        )  # [B] the team's TD error
        return delta.unsqueeze(-1).expand_as(q_taken), update
