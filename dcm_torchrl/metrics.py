"""Training metrics accumulated on the device, read back once per logging window.

Everything per step is a tensor op on ``[B]``/``[B, n]`` accumulators, so the hot loop never
synchronises with the host; :meth:`TrainingMetrics.pop_window` does one transfer per window.
"""

from __future__ import annotations

import torch

from dcm_torchrl.envs.base import Transition


class TrainingMetrics:
    """Episode statistics and dQ of the updates over a window of joint steps.

    Window values (see :meth:`pop_window`):

    - ``<success>_per_1000_steps``: terminations (captures / tasks finished) per 1000 steps of
      one environment, i.e. ``successes / (B * steps) * 1000`` (paper Fig. 4 / Fig. 7).
    - ``episode_return``: undiscounted return of the episodes that ended, averaged over robots.
    - ``episode_length``: their length in steps; ``episodes``: how many ended.
    - ``dq_mean`` / ``dq_abs_mean``: mean signed / absolute change of the updated Q entries
      (paper Fig. 2-3), overall and per robot, and split by the env's phases when it has them
      (``search/dq_mean``, ``push/robot_0/dq_abs_mean``, ... for box pushing).
    """

    def __init__(
        self,
        num_envs: int,
        n_agents: int,
        success_name: str,
        device: torch.device,
        phase_names: tuple[str, ...] = (),
    ):
        self.success_name = success_name
        self.n_agents = n_agents
        self.phase_names = tuple(phase_names)
        self._groups = torch.arange(len(self.phase_names), device=device)  # [P]
        self._return = torch.zeros(num_envs, n_agents, device=device)  # [B, n] running returns
        self._length = torch.zeros(num_envs, device=device)  # [B] running lengths
        # successes, episodes, return sum, length sum
        self._episode_sums = torch.zeros(4, device=device)
        # dq_sum, dq_abs_sum, entries per (group, robot); group 0 is "all", then one per phase
        self._dq = torch.zeros(3, 1 + len(self.phase_names), n_agents, device=device)  # [3, G, n]
        self.steps = 0

    def record(
        self,
        t: Transition,
        update_stats: dict[str, torch.Tensor],
        phase: torch.Tensor | None = None,
    ) -> None:
        """Accumulates one step; ``phase [B, n]`` is the phase index of each robot's state."""
        self._return += t.reward
        self._length += 1
        done = t.terminated | t.truncated  # [B]
        finished = done.to(self._return.dtype)
        self._episode_sums += torch.stack(
            (
                t.terminated.sum().to(finished.dtype),
                finished.sum(),
                (self._return.mean(-1) * finished).sum(),
                (self._length * finished).sum(),
            )
        )
        self._return *= (~done).unsqueeze(-1)
        self._length *= ~done
        share, dq = update_stats["share"], update_stats["dq"]  # [B, n]
        weight = share.unsqueeze(-1)  # [B, n, 1]
        if self.phase_names:
            in_phase = phase.unsqueeze(-1) == self._groups  # [B, n, P]
            weight = torch.cat((weight, weight * in_phase), dim=-1)  # [B, n, G]
        per_group = torch.stack(
            (weight * dq.unsqueeze(-1), weight * dq.abs().unsqueeze(-1), weight)
        )
        self._dq += per_group.sum(1).transpose(-1, -2)  # [3, G, n]
        self.steps += 1

    def pop_window(self, num_envs: int) -> dict[str, float]:
        """Averages over the window since the last call, then starts a new window."""
        successes, episodes, return_sum, length_sum = self._episode_sums.tolist()
        dq_sum, dq_abs_sum, entries = self._dq.tolist()  # [G][n] each
        steps = max(self.steps, 1)
        out = {
            f"{self.success_name}_per_1000_steps": 1000.0 * successes / (steps * num_envs),
            "episodes": episodes,
        }
        if episodes > 0:
            out["episode_return"] = return_sum / episodes
            out["episode_length"] = length_sum / episodes
        for g, prefix in enumerate(("", *(f"{p}/" for p in self.phase_names))):
            total = max(sum(entries[g]), 1.0)
            out[f"{prefix}dq_mean"] = sum(dq_sum[g]) / total
            out[f"{prefix}dq_abs_mean"] = sum(dq_abs_sum[g]) / total
            for i in range(self.n_agents):
                count = max(entries[g][i], 1.0)
                out[f"{prefix}robot_{i}/dq_mean"] = dq_sum[g][i] / count
                out[f"{prefix}robot_{i}/dq_abs_mean"] = dq_abs_sum[g][i] / count
        self._episode_sums.zero_()
        self._dq.zero_()
        self.steps = 0
        return out
