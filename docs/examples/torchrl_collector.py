"""Tabular and neural DCM-MultiQ trained from TorchRL's own Collector, without our trainer.

    python docs/examples/torchrl_collector.py

The package's learner is the only piece of ours in the loop: TorchRL's ``Collector`` steps the
env with the learner's policy (a ``TensorDictSequential`` of the Q function and the
exploration module) and hands back ``[B, T]`` batches in TorchRL's multi-agent layout, which
``learner.update`` takes as they are. The tabular learner learns from an external
``TensorDictReplayBuffer``; the neural one keeps its own (on ``LazyTensorStorage``, with its
Adam steps and soft target updates). ``tests/test_learners.py`` runs both and checks that the
greedy policy improves (docs/neural.md).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.config import DCMConfig, MLPQConfig
from dcm_torchrl.envs import MovingTargetEnv
from dcm_torchrl.evaluation import GreedyEvaluator
from dcm_torchrl.modules import q_value_module

B, T = 16, 20  # environments, steps per collected batch


def make_env(encoding: str, seed: int, max_steps: int = 500) -> MovingTargetEnv:
    return MovingTargetEnv(
        n_robots=2, num_envs=B, grid_size=5, encoding=encoding, seed=seed, max_steps=max_steps
    )


def greedy_captures(learner, encoding: str, seed: int = 100) -> float:
    """Captures per 1000 steps of the greedy policy on a fresh env (its own seed).

    Episodes of at most 100 steps: the evaluator plays the episodes it started to their end,
    and a policy that never catches the target would otherwise add up to 500 steps to it."""
    (result,) = GreedyEvaluator(make_env(encoding, seed, max_steps=100), seed).evaluate(
        learner.action_values, steps=300
    )
    return result["captures_per_1000_steps"]


def collector(env, policy, batches: int) -> Collector:
    """TorchRL's Collector: ``batches`` batches of ``[B, T]`` transitions."""
    return Collector(
        env,
        policy,
        frames_per_batch=B * T,
        total_frames=B * T * batches,
        auto_register_policy_transforms=False,
    )


def train_tabular(batches: int = 25, seed: int = 0):
    """Tabular DCM (Boltzmann T = 1): Collector -> replay buffer -> the exact tabular step.

    ``alpha = 0.1``, not the paper's 0.9: replay revisits each transition many times, and with
    0.9 an entry is little more than its last sampled target (seeds 0-2: the greedy policy
    then reaches 39-104 captures here instead of 175-213).
    """
    torch.manual_seed(seed)  # TorchRL's RandomSampler draws from torch's global generator
    env = make_env("index", seed)
    learner = build_learner(DCMConfig(alpha=0.1), env, seed=seed)
    policy = TensorDictSequential(q_value_module(learner.q_table), learner.policy)
    data = collector(env, policy, batches)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
    for batch in data:  # [B, T]
        buffer.extend(batch.reshape(-1))
        for _ in range(T):
            learner.update(buffer.sample())  # [256] transitions
    data.shutdown()
    return learner


def train_neural(batches: int = 25, seed: int = 0):
    """Neural DCM on the env's features: Collector -> ``learner.update`` (its own buffer,
    ``T`` Adam steps per collected batch, one per joint step as in the trainer)."""
    env = make_env("features", seed)
    q = MLPQConfig(learning_starts=B * T, batch_size=128, updates_per_step=T)
    learner = build_learner(DCMConfig(), env, seed=seed, q=q)
    policy = TensorDictSequential(q_value_module(learner.q_network), learner.policy)
    data = collector(env, policy, batches)
    for batch in data:  # [B, T]
        learner.update(batch.reshape(-1))
    data.shutdown()
    return learner


if __name__ == "__main__":
    for name, train, encoding in (
        ("tabular", train_tabular, "index"),
        ("neural", train_neural, "features"),
    ):
        before = greedy_captures(train(batches=0), encoding)
        after = greedy_captures(train(), encoding)
        print(f"{name} DCM: greedy captures per 1000 steps {before:.1f} -> {after:.1f}")
