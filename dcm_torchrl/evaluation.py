"""Greedy evaluation: how well does the learned policy do when it stops exploring?

Training curves mix learning with exploration (Boltzmann at T = 1 keeps trying bad moves), so
they understate what the tables have learned, and a decaying dQ says nothing about it. The
evaluator runs the greedy policy of the current tables (ties broken at random) on an
environment of its own, with the training env's layout but its own random stream, and reports
successes per 1000 steps and the mean number of steps to finish, next to the hand-coded
reference policy and, for box pushing, the BFS optimum.
"""

from __future__ import annotations

import torch

from dcm_torchrl.envs import MultiRobotGridEnv
from dcm_torchrl.metrics import per_1000_steps, success_metric
from dcm_torchrl.modules import greedy_random_ties
from dcm_torchrl.rng import CounterRNG, env_keys, run_seeds


class GreedyEvaluator:
    """Runs ``steps`` joint steps of a greedy policy on ``env`` (all of its environments).

    Args:
        env: the evaluation env (its own instance; see :meth:`MultiRobotGridEnv.adopt_layout`).
        seed: seeds the tie-breaking streams (run ``r`` of a multi-run env: ``seed + r``).
    """

    def __init__(self, env: MultiRobotGridEnv, seed: int):
        self.env = env
        seeds = run_seeds(seed, env.n_runs)
        self.rng = CounterRNG(env_keys(seeds, env.envs_per_run, device=env.device))

    @torch.no_grad()
    def evaluate(self, q_values, steps: int, *, on_state_index: bool = False) -> list[dict]:
        """Results per run of the env (one dict for a single-run env, in a list).

        ``q_values``: a callable ``observations -> [B, n, A]`` (a learner's action values, a
        QTable); ``on_state_index=True`` feeds it the state index whatever the env's encoding
        (a fixed table such as the reference policy's).
        """
        env = self.env
        env.reset()
        length = torch.zeros(env.num_envs, device=env.device)  # [B]
        # per env: successes, truncations, length sum of successes
        sums = torch.zeros(env.num_envs, 3, device=env.device)  # [B, 3]
        for _ in range(steps):
            observation = env.state_index() if on_state_index else env.observation()[0]
            t = env.step_tensors(greedy_random_ties(q_values(observation), self.rng))
            self.rng.advance()
            length += 1
            sums += torch.stack((t.terminated, t.truncated, length * t.terminated), -1)
            length *= ~(t.terminated | t.truncated)
            env.reset_finished(t.terminated | t.truncated)
        per_run = env.run_view(sums.double()).sum(1).tolist()  # [R][3]
        results = []
        for successes, truncations, length_sum in per_run:
            out = {
                success_metric(env.success_name): per_1000_steps(
                    successes, steps, env.envs_per_run
                ),
                "episodes_finished": successes,
                "episodes_truncated": truncations,
            }
            # NaN, not absent, when nothing finished: every evaluation logs the same keys.
            out["steps_to_finish"] = length_sum / successes if successes > 0 else float("nan")
            results.append(out)
        return results
