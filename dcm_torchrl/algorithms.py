"""From an algorithm config to a learner: Q table, loss module, tabular update, policy.

The algorithms differ only in the formula of their TD error (the loss module and its
correlation matrix); the table, the batched update and action selection are shared. Registry:
``ALGORITHMS[name](algo_config, env, seed) -> Learner``, where ``seed`` is one int, or one per
independent run of ``env`` (``env.n_runs``; the learner then holds ``[R, n, S, A]`` tables).

``reference`` is no learner but the env's hand-coded policy (the chaser of the moving target, the
BFS policy of box pushing), expressed as a fixed Q table ``env.reference_values()``, so that it
runs through the same loop and logs the same curves.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dcm_torchrl.config import (
    DCMConfig,
    HystereticConfig,
    IQLConfig,
    ReferenceConfig,
    TabularQConfig,
    VDNConfig,
)
from dcm_torchrl.envs import MultiRobotGridEnv
from dcm_torchrl.envs.base import Transition
from dcm_torchrl.modules import BoltzmannPolicy, EpsilonGreedyPolicy, QTable, Schedule
from dcm_torchrl.objectives import (
    MultiQLoss,
    MultiRobotTDLoss,
    TabularQUpdate,
    VDNLoss,
    make_correlation,
)


class NoUpdate:
    """The update of a fixed policy: changes nothing, reports no updated entries."""

    def step(self, t: Transition) -> dict[str, torch.Tensor]:
        zeros = torch.zeros_like(t.reward)  # [B, n]
        return {"dq": zeros, "share": zeros}


@dataclass
class Learner:
    q_table: QTable
    loss: MultiRobotTDLoss | None
    update: TabularQUpdate | NoUpdate
    policy: BoltzmannPolicy | EpsilonGreedyPolicy


def _seeds(seed: int | list[int]) -> list[int]:
    return [int(seed)] if isinstance(seed, int) else [int(s) for s in seed]


def _table(env: MultiRobotGridEnv, init: float = 0.0) -> QTable:
    """One shared ``[n, S, A]`` table, or ``[R, n, S, A]`` for a multi-run env."""
    runs = env.n_runs if env.n_runs > 1 else None
    return QTable(env.n_robots, env.n_states, env.n_actions, init=init, n_runs=runs).to(env.device)


def make_policy(
    cfg: TabularQConfig, seed: int | list[int], device
) -> BoltzmannPolicy | EpsilonGreedyPolicy:
    """The exploration policy of a config: Boltzmann or epsilon-greedy, constant or annealed."""
    seeds = _seeds(seed)
    if cfg.exploration == "boltzmann":
        schedule = Schedule(cfg.temperature, cfg.temperature_final, cfg.anneal_steps, "geometric")
        return BoltzmannPolicy(cfg.temperature, schedule=schedule, seeds=seeds, device=device)
    schedule = Schedule(cfg.epsilon, cfg.epsilon_final, cfg.anneal_steps, "linear")
    return EpsilonGreedyPolicy(cfg.epsilon, schedule=schedule, seeds=seeds, device=device)


def _tabular_learner(
    cfg: TabularQConfig,
    env: MultiRobotGridEnv,
    seed: int,
    *,
    loss_class=MultiQLoss,
    loss_args=(),
    alpha: float | None = None,
    beta: float | None = None,
) -> Learner:
    """The shared mechanism: a table, a TD formula (``loss_class``), the exact step, Boltzmann."""
    q_table = _table(env, init=cfg.init_q)
    loss = loss_class(
        q_table,
        *loss_args,
        gamma=cfg.gamma,
        waiting=cfg.waiting,
        waiting_reward=cfg.waiting_reward,
    )
    return Learner(
        q_table=q_table,
        loss=loss,
        update=TabularQUpdate(
            loss,
            alpha=cfg.alpha if alpha is None else alpha,
            beta=beta,
            duplicates=env.envs_per_run > 1,
        ),
        policy=make_policy(cfg, seed, env.device),
    )


def build_dcm(cfg: DCMConfig, env: MultiRobotGridEnv, seed: int) -> Learner:
    f = make_correlation(
        cfg.correlation, env.n_robots, self_weight=cfg.self_weight, radius=cfg.radius
    )
    return _tabular_learner(cfg, env, seed, loss_args=(f.to(env.device),), beta=cfg.beta)


def build_iql(cfg: IQLConfig, env: MultiRobotGridEnv, seed: int) -> Learner:
    f = make_correlation("identity", env.n_robots)
    return _tabular_learner(cfg, env, seed, loss_args=(f.to(env.device),))


def build_hysteretic(cfg: HystereticConfig, env: MultiRobotGridEnv, seed: int) -> Learner:
    f = make_correlation("identity", env.n_robots)
    return _tabular_learner(cfg, env, seed, loss_args=(f.to(env.device),), beta=cfg.beta)


def build_vdn(cfg: VDNConfig, env: MultiRobotGridEnv, seed: int) -> Learner:
    alpha = cfg.alpha / env.n_robots if cfg.step == "joint" else cfg.alpha
    return _tabular_learner(cfg, env, seed, loss_class=VDNLoss, alpha=alpha)


def build_reference(cfg: ReferenceConfig, env: MultiRobotGridEnv, seed: int) -> Learner:
    if not hasattr(env, "reference_values"):
        raise ValueError(f"algo=reference: {type(env).__name__} has no hand-coded reference policy")
    env.reset()  # the reference may depend on the episode layout (the box's cell)
    q_table = _table(env)
    runs = q_table.run_tables()  # [R, n, S, A]
    for r in range(env.n_runs):  # once, at build time: each run's own layout
        runs.data[r].copy_(env.reference_values(run=r).expand_as(runs[r]))
    # A tiny temperature: greedy, with uniform tie-breaking between equally good moves.
    policy = BoltzmannPolicy(1e-3, seeds=_seeds(seed), device=env.device)
    return Learner(q_table=q_table, loss=None, update=NoUpdate(), policy=policy)


ALGORITHMS = {
    "dcm": build_dcm,
    "iql": build_iql,
    "hysteretic": build_hysteretic,
    "vdn": build_vdn,
    "reference": build_reference,
}


def build_learner(cfg, env: MultiRobotGridEnv, seed: int | list[int]) -> Learner:
    if cfg.name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {cfg.name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[cfg.name](cfg, env, seed)
