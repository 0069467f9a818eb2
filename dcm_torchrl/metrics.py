"""Training metrics accumulated on the device, read back once per logging window.

Everything per step is a tensor op on ``[B]``/``[B, n]`` accumulators, so the hot loop never
synchronises with the host; :meth:`TrainingMetrics.pop_window` does one transfer per window.
"""

from __future__ import annotations

import torch

from dcm_torchrl.transition import Transition


def success_metric(success_name: str) -> str:
    """The key of a task's success rate, e.g. ``captures_per_1000_steps`` (paper Fig. 4 / 7)."""
    return f"{success_name}_per_1000_steps"


def per_1000_steps(successes, steps: int, envs: int):
    """Successes per 1000 steps of one environment: ``1000 * successes / (steps * envs)``
    (a float, or a tensor of them: one per run)."""
    return 1000.0 * successes / (steps * envs)


class TrainingMetrics:
    """Episode statistics and dQ of the updates over a window of joint steps, per run.

    Window values (see :meth:`pop_window`, one dict per independent run):

    - ``<success>_per_1000_steps``: terminations (captures / tasks finished) per 1000 steps of
      one environment, i.e. ``successes / (E * steps) * 1000`` (paper Fig. 4 / Fig. 7), with
      ``E`` the run's environments.
    - ``episode_return``: undiscounted return of the episodes that ended, averaged over robots.
    - ``episode_length``: their length in steps; ``episodes``: how many ended.
    - ``dq_mean`` / ``dq_abs_mean``: mean signed / absolute change of the updated Q entries
      (paper Fig. 2-3), overall and per robot, and split by the env's phases when it has them
      (``search/dq_mean``, ``push/robot_0/dq_abs_mean``, ... for box pushing).

    Why per-environment accumulators: a step only adds its values elementwise (a handful of
    fused-friendly ops, no reductions, no sync); the sums over environments and runs happen once
    per window in :meth:`pop_window`. Elementwise accumulation also makes a run's numbers
    independent of the other runs in the batch.
    """

    def __init__(
        self,
        num_envs: int,
        n_agents: int,
        success_name: str,
        device: torch.device,
        phase_names: tuple[str, ...] = (),
        n_runs: int = 1,
    ):
        self.success_name = success_name
        self.n_agents = n_agents
        self.n_runs = n_runs
        self.phase_names = tuple(phase_names)
        self._groups = torch.arange(len(self.phase_names), device=device)  # [P]
        self._return = torch.zeros(num_envs, n_agents, device=device)  # [B, n] running returns
        self._length = torch.zeros(num_envs, device=device)  # [B] running lengths
        # per env: successes, episodes, return sum, length sum
        self._episode_sums = torch.zeros(num_envs, 4, device=device)  # [B, 4]
        # per (stat, group, env, robot): dq_sum, dq_abs_sum, entries; group 0 "all", then phases
        groups = 1 + len(self.phase_names)
        self._dq = torch.zeros(3, groups, num_envs, n_agents, device=device)  # [3, G, B, n]

    def record(
        self,
        t: Transition,
        update_stats: dict[str, torch.Tensor],
        phase: torch.Tensor | None = None,
    ) -> None:
        """Accumulates one step; ``phase [B, n]`` is the phase index of each robot's state.

        Tensor work only (no host state changes), so that it can run inside a compiled step;
        the caller counts the steps and passes them to :meth:`pop_window`.
        """
        self._return += t.reward
        self._length += 1
        done = t.terminated | t.truncated  # [B]
        flags = torch.stack((t.terminated, done), -1).to(self._return.dtype)  # [B, 2]
        ended = torch.stack((self._return.mean(-1), self._length), -1) * flags[:, 1:]  # [B, 2]
        self._episode_sums += torch.cat((flags, ended), -1)  # [B, 4]
        keep = ~done
        self._return *= keep.unsqueeze(-1)
        self._length *= keep
        share, dq = update_stats["share"], update_stats["dq"]  # [B, n]
        weighted = share * dq  # [B, n]; share >= 0, so |share * dq| = share * |dq| exactly
        per_sample = (weighted, weighted.abs(), share)
        if torch.compiler.is_compiling():  # one add: inductor fuses the stack away
            self._dq[:, 0] += torch.stack(per_sample)  # [3, B, n]
        else:  # in place, no [3, B, n] temporary (three in-place adds compile to a select chain)
            for i, x in enumerate(per_sample):
                self._dq[i, 0] += x
        if self.phase_names:
            in_phase = phase == self._groups.view(-1, 1, 1)  # [P, B, n]
            self._dq[:, 1:] += torch.stack(per_sample).unsqueeze(1) * in_phase  # [3, P, B, n]

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The accumulators of the current window and the running episodes, for a checkpoint."""
        names = ("_return", "_length", "_episode_sums", "_dq")
        return {name.lstrip("_"): getattr(self, name).clone() for name in names}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        for name, value in state.items():
            getattr(self, f"_{name}").copy_(value)

    def pop_window(self, steps: int) -> list[dict[str, float]]:
        """Averages over the ``steps`` joint steps recorded since the last call, per run, then
        starts a new window.

        Every number is computed for all runs at once, in float64 on ``[R]`` columns, and read
        back in one transfer: with 1024 runs a window is one table, not 1024 loops of Python
        arithmetic. Sums over robots are taken one robot at a time, left to right, as a Python
        ``sum`` would, so each run's numbers are those it logs alone.
        """
        R, n = self.n_runs, self.n_agents
        steps = max(steps, 1)
        episode = self._episode_sums.double().view(R, -1, 4)  # [R, E, 4]
        envs_per_run = episode.shape[1]
        successes, episodes, return_sum, length_sum = episode.sum(1).unbind(-1)  # [R] each
        dq = self._dq.double()
        dq = dq.view(*dq.shape[:2], R, -1, n).sum(3)  # [3, G, R, n]
        keys = [success_metric(self.success_name), "episodes", "episode_return", "episode_length"]
        columns = [
            per_1000_steps(successes, steps, envs_per_run),  # [R]
            episodes,
            return_sum / episodes,
            length_sum / episodes,
        ]
        for g, prefix in enumerate(("", *(f"{p}/" for p in self.phase_names))):
            dq_sum, dq_abs_sum, entries = dq[:, g]  # [R, n] each
            # No update in a window is no data (NaN), not a dQ of zero: a phase that is never
            # reached must not look converged.
            total = _robot_sum(entries)  # [R]
            keys += [f"{prefix}dq_mean", f"{prefix}dq_abs_mean", f"{prefix}updates_per_step"]
            columns += [
                _ratios(_robot_sum(dq_sum), total),
                _ratios(_robot_sum(dq_abs_sum), total),
                total / steps,
            ]
            for i in range(n):
                keys += [f"{prefix}robot_{i}/dq_mean", f"{prefix}robot_{i}/dq_abs_mean"]
                columns += [
                    _ratios(dq_sum[:, i], entries[:, i]),
                    _ratios(dq_abs_sum[:, i], entries[:, i]),
                ]
        table = torch.stack(columns, -1).tolist()  # [R][keys]
        windows = []
        for row in table:
            out = dict(zip(keys, row, strict=True))
            if out["episodes"] <= 0:  # no episode ended: no return or length (not NaN)
                del out["episode_return"], out["episode_length"]
            windows.append(out)
        self._episode_sums.zero_()
        self._dq.zero_()
        return windows


def _robot_sum(x: torch.Tensor) -> torch.Tensor:
    """``[R, n] -> [R]``, added left to right (0 + x_0 + x_1 + ...), as Python's ``sum``."""
    total = torch.zeros_like(x[:, 0])
    for i in range(x.shape[1]):
        total = total + x[:, i]
    return total


def _ratios(total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``total / count`` where ``count > 0``, else NaN."""
    return torch.where(count > 0, total / count, torch.nan)
