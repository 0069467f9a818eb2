"""Issue 13: the evaluation counts what a frozen policy really does, truncated episodes included.

A hand-made policy on a fixed target: in environments 0 and 1 the robot walks to the target
(it always finishes, within the grid's Manhattan distance), in 2 and 3 it walks away from it (it
never does: every episode runs into the cutoff). The evaluator must count every episode that
started in its window, the truncated ones too, and say so in its rates; ``steps_to_finish``
alone (the mean over finished episodes, all that was reported before) hides the loop entirely.
"""

from __future__ import annotations

import math

import pytest
import torch

from dcm_torchrl.envs import MovingTargetEnv
from dcm_torchrl.evaluation import GreedyEvaluator, wilson_interval

UP, DOWN, LEFT, RIGHT = range(4)


def half_looping_policy(env: MovingTargetEnv):
    """Q values ``[B, 1, 4]`` whose greedy action goes to the target in envs 0-1, away in 2-3."""

    def q_values(observation):
        d = env.state["target"] - env.state["position"][:, 0]  # [B, 2] target - robot
        toward = torch.where(
            d[:, 0] != 0,
            torch.where(d[:, 0] > 0, DOWN, UP),
            torch.where(d[:, 1] > 0, RIGHT, LEFT),
        )  # [B]
        away = torch.where(d[:, 0] >= 0, UP, DOWN)  # vertical, away from the target's row
        action = torch.where(torch.arange(env.num_envs) < 2, toward, away)
        return torch.nn.functional.one_hot(action, 4).float().unsqueeze(1)  # [B, 1, 4]

    return q_values


def test_truncated_episodes_are_counted_and_the_window_is_played_out():
    env = MovingTargetEnv(n_robots=1, num_envs=4, grid_size=5, max_steps=10, target_moves=False,
                          seed=3)  # fmt: skip
    env.reset()
    evaluator = GreedyEvaluator(env, seed=3)
    (result,) = evaluator.evaluate(half_looping_policy(env), steps=25)
    # The looping envs start episodes at steps 0, 10 and 20; the last one is played out to 30.
    assert result["episodes_truncated"] == 6
    finished = result["episodes_finished"]
    assert finished >= 2 * 3  # each walk is at most 8 steps: at least 3 per env in 25 steps
    assert result["episodes"] == finished + 6
    assert result["success_rate"] == finished / (finished + 6)
    assert result["truncation_rate"] == 6 / (finished + 6)
    # truncated episodes count at their cutoff: the mean length is far above steps_to_finish
    expected = (result["steps_to_finish"] * finished + 6 * 10) / (finished + 6)
    assert result["steps_per_episode"] == pytest.approx(expected)
    assert result["steps_per_episode"] > result["steps_to_finish"] + 1
    low, high = wilson_interval(finished, finished + 6)
    assert result["success_rate_low"] == low and result["success_rate_high"] == high
    # every evaluation starts from the same clocks: the same episodes, the same numbers
    (again,) = evaluator.evaluate(half_looping_policy(env), steps=25)
    assert again == result


def test_wilson_interval():
    assert wilson_interval(0, 0)[0] != wilson_interval(0, 0)[0]  # NaN for no trials
    low, high = wilson_interval(10, 10)
    assert high == 1.0 and 0.69 < low < 0.73  # 10/10: [0.722, 1]
    low, high = wilson_interval(50, 100)
    assert math.isclose(low, 0.4038, abs_tol=1e-3) and math.isclose(high, 0.5962, abs_tol=1e-3)


def test_the_default_dcm_saved_policy_plays_near_the_chaser_on_a_small_grid():
    """Issue 13's check on the saved policy (not a timing test): the default DCM (step size and
    temperature annealed over the run) on a 5 x 5 grid with 2 robots, 3000 steps, played greedily
    at the end, reaches >= 93 % of the hand-coded chaser on every one of 3 seeds (measured
    95.6-97.0 % on seeds 5-9; an untrained table: far below)."""
    from helpers import config

    from dcm_torchrl.trainer import Trainer

    trainer = Trainer(config("robots=2", "env.grid_size=5", "total_steps=3000", "runs=3", "seed=5",
                             "eval_interval=3000", "eval_envs=32", "log_interval=500"))  # fmt: skip
    assert trainer.cfg.algo.alpha_final == 0.1  # the moving target's DCM preset
    trainer.train()
    for summary in trainer.summaries:
        final = summary["final"]
        ratio = (
            final["eval/captures_per_1000_steps"] / final["eval/reference_captures_per_1000_steps"]
        )
        assert ratio >= 0.93, (summary["seed"], ratio)
        assert final["eval/truncation_rate"] == 0.0
