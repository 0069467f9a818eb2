"""DCM-MultiQ (paper eq. 2-3): each robot bootstraps on the correlation-weighted values of all.

    V_j     = max_a Q_j(s'_j, a)                                   # [B, n]
    y_i     = R_i + gamma * (1 - terminated) * sum_j f(i, j) V_j   # [B, n]
    delta_i = y_i - Q_i(s_i, a_i)                                  # TD error, [B, n]

with ``f`` a row-stochastic correlation matrix (:mod:`~dcm_torchrl.objectives.correlation`):
uniform ``1/n`` in the paper; ``f = I`` is independent Q-learning.
"""

from __future__ import annotations

import torch
from torch import nn

from dcm_torchrl.objectives.common import MultiRobotTDLoss
from dcm_torchrl.objectives.correlation import mix


class DCMLoss(MultiRobotTDLoss):
    """DCM-MultiQ (and, with ``f = I``, independent Q-learning) over per-robot Q values.

    ``y_i = R_i + gamma * (1 - terminated) * sum_j f(i, j) V_j(s'_j)``, ``delta_i = y_i - Q_i``.

    Args:
        q_network: maps local states ``[*B, n]`` to action values ``[*B, n, A]``.
        correlation: module returning ``f`` as ``[n, n]`` (static) or ``[B, n, n]`` (dynamic,
            from the robots' positions after the step); its ``form`` attribute, ``(a, b)`` when
            ``f = a I + b 11^T`` and None otherwise, selects the ``O(n)`` fast path of
            :func:`~dcm_torchrl.objectives.correlation.mix`.
        gamma, waiting, waiting_reward: see :class:`MultiRobotTDLoss`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from dcm_torchrl.modules import QTable
        >>> from dcm_torchrl.objectives.correlation import StaticCorrelation, uniform
        >>> loss = DCMLoss(QTable(2, 5, 4), StaticCorrelation(uniform(2)), gamma=0.9)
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

    bootstraps_on_max = True  # the target is built from V_j = max_a Q_j(s'_j, a) alone

    def __init__(self, q_network: nn.Module, correlation: nn.Module, **kwargs):
        super().__init__(q_network, **kwargs)
        self.correlation = correlation

    @property
    def reads_positions(self) -> bool:
        """Only a dynamic ``f`` (``neighbors``) reads the robots' positions."""
        return getattr(self.correlation, "reads_positions", True)

    def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
        reward, acting, update = self._waiting_rules(reward, waiting)
        f = self.correlation(next_position)  # f(i, j)     [n, n], or [B, n, n] when dynamic
        form = getattr(self.correlation, "form", None)  # (a, b) if f = a I + b 11^T: O(n) mix
        V = next_q.detach().amax(-1)  # V_j(s'_j)   [B, n]
        if self.waiting == "excluded":  # row i of f renormalised over the robots that acted
            acted = acting.to(V.dtype)  # [B, n]
            tiny = torch.finfo(V.dtype).tiny
            fV = mix(f, acted * V, form) / mix(f, acted, form).clamp_min(tiny)
        else:
            fV = mix(f, V, form)  # sum_j f(i, j) V_j   [B, n]
        not_done = (~terminated).unsqueeze(-1).to(reward.dtype)  # [B, 1]
        y = reward + self.gamma * not_done * fV  # y_i   [B, n]
        return y - q_taken, update  # delta_i = y_i - Q_i(s_i, a_i)


#: The name the package used before (``MultiQ`` is the paper's): the same class.
MultiQLoss = DCMLoss
