"""The batched joint step that environments produce and learners consume.

It lives apart from ``envs/`` because it is the contract between the two sides: an env's lean
path (:meth:`~dcm_torchrl.envs.MultiRobotGridEnv.step_tensors`) returns it, and the objectives,
the metrics and the theory tool's self-loop read it, without depending on any environment.
"""

from __future__ import annotations

from typing import NamedTuple

import torch


class Transition(NamedTuple):
    """One batched joint step, as the learners consume it (lean path).

    Shapes: ``B`` environments, ``n`` robots.
    """

    observation: torch.Tensor  # [B, n] int64 state index before the step
    waiting: torch.Tensor  # [B, n] bool, robot took no part in the step (already waiting)
    action: torch.Tensor  # [B, n] int64
    reward: torch.Tensor  # [B, n] float
    next_observation: torch.Tensor  # [B, n] int64, before any reset
    next_waiting: torch.Tensor  # [B, n] bool
    terminated: torch.Tensor  # [B] bool
    truncated: torch.Tensor  # [B] bool
    # [B, n, 2] int64 after the step; None where the caller asked for none
    # (step_tensors(with_positions=False): the trainer, when its loss reads no positions)
    next_position: torch.Tensor | None
