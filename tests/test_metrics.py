"""The training metrics of a window, against numbers worked out by hand."""

from __future__ import annotations

import math

import torch

from dcm_torchrl.metrics import TrainingMetrics
from dcm_torchrl.transition import Transition


def _step(reward, terminated, truncated) -> Transition:
    reward = torch.tensor(reward)  # [B, n]
    B, n = reward.shape
    zeros = torch.zeros(B, n, dtype=torch.int64)
    return Transition(
        observation=zeros,
        waiting=zeros.bool(),
        action=zeros,
        reward=reward,
        next_observation=zeros,
        next_waiting=zeros.bool(),
        terminated=torch.tensor(terminated),
        truncated=torch.tensor(truncated),
        next_position=torch.zeros(B, n, 2, dtype=torch.int64),
    )


def test_a_window_of_two_runs_by_hand():
    """Two runs of two environments, two robots, two phases, over two steps. Run 0 ends one
    episode (a capture) and updates; run 1 ends none and updates nothing in phase 1."""
    metrics = TrainingMetrics(4, 2, "captures", torch.device("cpu"), ("search", "push"), n_runs=2)
    phase = torch.tensor([[0, 1], [0, 0], [0, 0], [0, 0]])  # [B, n]
    share = torch.tensor([[1.0, 0.5], [0.5, 0.0], [1.0, 1.0], [0.0, 0.0]])  # [B, n]
    dq = torch.tensor([[2.0, -4.0], [-2.0, 8.0], [1.0, -3.0], [5.0, 5.0]])  # [B, n]
    stats = {"share": share, "dq": dq}
    rewards = [[-1.0, -1.0], [-1.0, 179.0], [-1.0, -1.0], [0.0, -90.0]]
    metrics.record(_step(rewards, [False] * 4, [False] * 4), stats, phase)
    metrics.record(_step(rewards, [False, True, False, False], [False] * 4), stats, phase)
    run0, run1 = metrics.pop_window(2)

    # run 0: env 1 captured at step 2: return (mean over robots) 2 * (-1 + 179) / 2 = 178
    assert run0["captures_per_1000_steps"] == 1000.0 * 1 / (2 * 2)
    assert run0["episodes"] == 1 and run0["episode_return"] == 178.0
    assert run0["episode_length"] == 2.0
    # all phases, both steps: sum(share * dq) = 2 * (2 - 2 - 1) = -2 over 2 * 2 entries
    assert run0["dq_mean"] == -2 / 4 and run0["dq_abs_mean"] == 2 * (2 + 2 + 1) / 4
    assert run0["updates_per_step"] == 4 / 2
    # per robot: robot 0 (2 - 1) per step over 1.5 entries; robot 1 -2 over 0.5
    assert run0["robot_0/dq_mean"] == 2 * (2 - 1) / 3 and run0["robot_1/dq_mean"] == -4.0
    assert run0["push/dq_mean"] == -4.0 and run0["search/robot_0/dq_mean"] == 2 / 3
    assert math.isnan(run0["search/robot_1/dq_mean"])  # robot 1 of run 0 never updated in search
    # run 1: no episode ended (no return, no length), nothing in the push phase (NaN, not 0)
    assert run1["episodes"] == 0 and "episode_return" not in run1 and "episode_length" not in run1
    assert run1["captures_per_1000_steps"] == 0.0
    assert run1["dq_mean"] == (1 - 3) / 2 and run1["updates_per_step"] == 4 / 2
    assert math.isnan(run1["push/dq_mean"]) and run1["push/updates_per_step"] == 0.0
    # a new window starts empty
    assert math.isnan(metrics.pop_window(1)[0]["dq_mean"])
