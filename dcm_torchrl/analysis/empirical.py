"""The empirical check: the package's real update code, iterated on a self-loop.

Why a module of its own: the linear model (:mod:`dcm_torchrl.analysis.linear`) is only worth
something if the code does what it says. This module runs the learner the package trains with
(``build_learner``, :class:`~dcm_torchrl.objectives.TabularQUpdate` on a
:class:`~dcm_torchrl.modules.QTable`) on one state with one action, where ``V = Q`` holds exactly,
and compares the trajectory with the model's fixed point and rates (docs/theory.md, section 6). It
is the one part of the analysis that depends on the learner code.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from types import SimpleNamespace

import torch

from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.analysis.from_config import linearise, theory_of
from dcm_torchrl.analysis.linear import (
    DTYPE,
    as_correlation,
    fixed_point,
    spectrum,
)
from dcm_torchrl.objectives.correlation import StaticCorrelation
from dcm_torchrl.transition import Transition


def self_loop_learner(cfg, n: int, matrix=None):
    """The package's own learner for ``cfg`` (``build_learner``) on one state with one action.

    One state and one action make ``V = Q`` exact, which is the paper's linearisation. The table
    is built in double precision, so that errors can be followed over many orders of magnitude;
    ``matrix`` replaces a DCM learner's correlation.
    """

    env = SimpleNamespace(
        n_robots=n,
        n_runs=1,
        envs_per_run=2,  # the checks may step several copies of a transition at once
        n_states=1,
        n_actions=1,
        encoding="index",
        device=torch.device("cpu"),
    )
    learner = build_learner(cfg, env, seed=0, dtype=DTYPE)  # the update's scratch follows it
    if matrix is not None:
        learner.loss.correlation = StaticCorrelation(as_correlation(matrix, n))
    return learner


def self_loop_transition(
    reward, position=None, terminal: bool = False, num_envs: int = 1
) -> Transition:
    """Every robot in state 0 takes action 0 and stays (``s' = s``), with fixed rewards ``[n]``.

    ``num_envs > 1`` repeats it: every environment hits the same entries, which the update
    averages, so the trajectory must not change. ``terminal``: the step terminates the episode.
    """
    reward = torch.as_tensor(reward, dtype=DTYPE)  # [n], the table's precision
    n = reward.shape[0]
    zeros = torch.zeros(num_envs, n, dtype=torch.int64)  # [B, n]
    no = torch.zeros(num_envs, n, dtype=torch.bool)  # [B, n]
    position = torch.zeros(n, 2, dtype=torch.int64) if position is None else position
    return Transition(
        observation=zeros,
        waiting=no,
        action=zeros,
        reward=reward.expand(num_envs, n),
        next_observation=zeros,
        next_waiting=no,
        terminated=torch.full((num_envs,), terminal),
        truncated=torch.zeros(num_envs, dtype=torch.bool),
        next_position=torch.as_tensor(position, dtype=torch.int64).expand(num_envs, n, 2),
    )


@contextmanager
def single_thread():
    """Runs torch on one intra-op thread, then restores the previous count.

    Why: the self-loop's tensors have 8 elements, and on a shared CPU a reduction that wakes a
    second OpenMP thread waits for a scheduler slice: ``max(-1)`` on ``[1, 8, 1]`` took 7 ms with
    two threads and 3 us with one on the 2-core development machine. The thread count is global
    state; it is restored on the way out, exceptions included.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@torch.no_grad()
def iterate_update(learner, transition: Transition, steps: int) -> torch.Tensor:
    """Runs ``learner.update(transition)`` ``steps`` times; the visited entries, ``[steps + 1, n]``."""
    obs, act = transition.observation[:1], transition.action[:1]  # [1, n]

    def entries():
        return learner.action_values(obs).gather(-1, act.unsqueeze(-1))[0, :, 0].clone()  # [n]

    history = [entries()]
    with single_thread():
        for _ in range(steps):
            learner.update(transition)
            history.append(entries())
    return torch.stack(history)  # [steps + 1, n]


def used_correlation(learner, transition: Transition) -> torch.Tensor | None:
    """The ``f [n, n]`` the loss actually uses (StaticCorrelation stores float32), or None."""
    correlation = getattr(learner.loss, "correlation", None)
    if correlation is None:
        return None
    f = correlation(transition.next_position[:1])  # [n, n] or [1, n, n]
    return f.reshape(f.shape[-2:]).to(DTYPE)


def measured_rate(errors: torch.Tensor, window: int = 20) -> float:
    """Geometric-mean ratio ``e_{k+1} / e_k`` over the last ``window`` steps above the noise."""
    errors = errors.to(DTYPE)
    floor = 1e-9 * max(1.0, errors.abs().max().item())
    valid = int((errors > floor).long().cumprod(0).sum())  # leading run of errors above it
    if valid < 2:
        return math.nan
    e = errors[max(0, valid - window - 1) : valid]
    return float((e[-1] / e[0]) ** (1.0 / (len(e) - 1)))


def empirical_check(
    cfg, n: int, *, matrix=None, position=None, reward=None, q0=None, steps=200, terminal=False
) -> dict:
    """Iterates the real update on a self-loop and compares it with the linear model.

    Returns the trajectory and the prediction: ``history [steps + 1, n]``, ``q_star [n]`` (the
    limit; for VDN it depends on ``q0``), ``predicted`` (the rate of the slowest mode that moves)
    and ``measured`` (the observed error ratio; for VDN on the sum, the only part that moves).
    """
    learner = self_loop_learner(cfg, n, matrix=matrix)
    reward = torch.linspace(-1.0, 2.0, n, dtype=DTYPE) if reward is None else reward
    q0 = torch.zeros(n, dtype=DTYPE) if q0 is None else torch.as_tensor(q0, dtype=DTYPE)
    learner.q_table.table.data[:, 0, 0] = q0
    t = self_loop_transition(reward, position=position, terminal=terminal)
    f = used_correlation(learner, t)
    pieces = linearise(cfg, n, f, terminal=terminal)
    history = iterate_update(learner, t, steps)  # [steps + 1, n]
    first = pieces[0][3]
    q_star = fixed_point(first, reward, q0)
    if theory_of(cfg).team:
        errors = (history.sum(-1) - q_star.sum()).abs()  # [steps + 1]
        ones = torch.ones(n, dtype=DTYPE) / math.sqrt(n)
        drift = history - q0 - ((history - q0) @ ones).unsqueeze(-1) * ones  # [steps + 1, n]
        extra = {"orthogonal_drift": float(drift.abs().max())}
        predicted = float(spectrum(first.A).radius_off_marginal)
    else:
        errors = (history - q_star).abs().max(-1).values  # [steps + 1] sup-norm error
        extra = {}
        radii = [float(spectrum(p[3].A).radius) for p in pieces]
        predicted = radii[0] if len(radii) == 1 else (min(radii), max(radii))
    return {
        "history": history,
        "q_star": q_star,
        "errors": errors,
        "predicted": predicted,
        "measured": measured_rate(errors),
        "final_error": float(errors[-1]),
        **extra,
    }
