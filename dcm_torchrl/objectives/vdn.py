"""Value decomposition (Sunehag et al., 2018) over per-robot tables: ``Q_tot = sum_i Q_i``."""

from __future__ import annotations

import torch

from dcm_torchrl.objectives.common import MultiRobotTDLoss

#: How far one team TD error moves each robot's entry (see :func:`vdn_entry_rate`).
VDN_STEPS = ("joint", "per_robot")


def vdn_entry_rate(alpha: float, n: int, step: str) -> float:
    """The rate at which each of the ``n`` robots' entries moves with the team TD error.

    ``joint``: ``alpha / n``, so that ``Q_tot`` moves ``alpha * delta``, the tabular step of one
    joint learner (stable for every n). ``per_robot``: ``alpha``, the gradient's step, so that
    ``Q_tot`` moves ``n * alpha * delta`` (diverges from ``n (1 - gamma) alpha >= 2``, see
    docs/theory.md).
    """
    return alpha / n if step == "joint" else float(alpha)


class VDNLoss(MultiRobotTDLoss):
    """Value decomposition (Sunehag et al., 2018): ``Q_tot = sum_i Q_i(s_i, a_i)``.

    One TD error for the team, shared by every robot:

        delta = sum_i R_i + gamma * (1 - terminated) * sum_j V_j(s'_j) - sum_j Q_j(s_j, a_j)

    Under ``waiting="excluded"`` the waiting robots are left out of both sums; under ``frozen``
    they stay in (their waiting-state values are 0) but are not updated.

    The gradient of ``0.5 * delta^2`` moves every ``Q_j`` by the same ``delta``; in the tabular
    step each robot's entry moves by ``alpha * delta``, so ``Q_tot`` moves by ``n * alpha * delta``
    (see :func:`vdn_entry_rate` for the stable default).
    """

    bootstraps_on_max = True  # the target is built from V_j = max_a Q_j(s'_j, a) alone
    reads_positions = False  # the team's sum needs no positions

    def td_error(self, q_taken, next_q, reward, terminated, waiting, next_position=None):
        reward, acting, update = self._waiting_rules(reward, waiting)
        member = acting.to(reward.dtype) if self.waiting == "excluded" else torch.ones_like(reward)
        next_value = next_q.detach().amax(-1)  # V_j(s'_j), [B, n]
        not_done = (~terminated).unsqueeze(-1).to(reward.dtype)  # [B, 1]
        delta = (
            (reward * member).sum(-1, keepdim=True)
            + self.gamma * not_done * (next_value * member).sum(-1, keepdim=True)
            - (q_taken * member).sum(-1, keepdim=True)
        )  # [B, 1] the team's TD error
        return delta.expand_as(q_taken), update
