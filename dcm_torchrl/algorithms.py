"""From an algorithm config to a learner: Q table, loss module, tabular update, policy.

The algorithms differ only in the formula of their TD error (the loss module and its
correlation matrix); the table, the batched update and action selection are shared. Registry:
``ALGORITHMS[name](algo_config, n_agents, n_states, n_actions, device, seed) -> Learner``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dcm_torchrl.config import DCMConfig, IQLConfig, TabularQConfig
from dcm_torchrl.modules import BoltzmannPolicy, QTable
from dcm_torchrl.objectives import MultiQLoss, TabularQUpdate, make_correlation


@dataclass
class Learner:
    q_table: QTable
    loss: MultiQLoss
    update: TabularQUpdate
    policy: BoltzmannPolicy


def _tabular_learner(
    cfg: TabularQConfig, correlation, n_states, n_actions, device, seed
) -> Learner:
    n_agents = correlation.n_agents
    q_table = QTable(n_agents, n_states, n_actions, init=cfg.init_q).to(device)
    loss = MultiQLoss(
        q_table,
        correlation.to(device),
        gamma=cfg.gamma,
        waiting=cfg.waiting,
        waiting_reward=cfg.waiting_reward,
    )
    return Learner(
        q_table=q_table,
        loss=loss,
        update=TabularQUpdate(loss, alpha=cfg.alpha),
        policy=BoltzmannPolicy(cfg.temperature, seed=seed, device=device),
    )


def build_dcm(cfg: DCMConfig, n_agents, n_states, n_actions, device, seed) -> Learner:
    correlation = make_correlation(cfg.correlation, n_agents, self_weight=cfg.self_weight)
    return _tabular_learner(cfg, correlation, n_states, n_actions, device, seed)


def build_iql(cfg: IQLConfig, n_agents, n_states, n_actions, device, seed) -> Learner:
    return _tabular_learner(
        cfg, make_correlation("identity", n_agents), n_states, n_actions, device, seed
    )


ALGORITHMS = {"dcm": build_dcm, "iql": build_iql}


def build_learner(cfg, n_agents: int, n_states: int, n_actions: int, device, seed: int) -> Learner:
    if cfg.name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {cfg.name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[cfg.name](cfg, n_agents, n_states, n_actions, torch.device(device), seed)
