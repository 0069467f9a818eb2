"""The learner seam: what the trainer uses, and the same learner fed by TorchRL's own pieces."""

from __future__ import annotations

import torch
from helpers import config
from tensordict.nn import TensorDictSequential

from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.envs import MovingTargetEnv, make_env
from dcm_torchrl.learners import Learner, TabularLearner
from dcm_torchrl.modules import q_value_module


def _learner_and_env(*overrides, num_envs=8):
    cfg = config("robots=3", f"num_envs={num_envs}", *overrides)
    env = make_env(cfg.env, n_robots=cfg.robots, num_envs=num_envs, seed=4)
    return build_learner(cfg.algo, env, seed=4), env


def test_update_on_torchrl_tensordicts_is_the_lean_step():
    """Stepping the env through TorchRL's public API and updating from its TensorDicts gives
    bit for bit the tables and diagnostics of the trainer's lean path."""
    for algo in ("dcm", "vdn", "hysteretic"):
        lean_learner, lean_env = _learner_and_env(f"algo={algo}")
        td_learner, td_env = _learner_and_env(f"algo={algo}")
        assert isinstance(td_learner, Learner)
        actions = torch.randint(0, 4, (120, 8, 3), generator=torch.Generator().manual_seed(0))
        lean_env.reset()
        td = td_env.reset()
        for action in actions:
            t = lean_env.step_tensors(action)
            lean_env.reset_finished(t.terminated | t.truncated)
            td["agents", "action"] = action
            out, td = td_env.step_and_maybe_reset(td)
            a, b = lean_learner.update(t), td_learner.update(out)
            assert torch.equal(a["dq"], b["dq"]) and torch.equal(a["share"], b["share"])
        assert torch.equal(lean_learner.q_table.table, td_learner.q_table.table), algo
        assert lean_learner.q_table.table.abs().sum() > 0


def test_the_tabular_dcm_trains_from_a_torchrl_collector_and_replay_buffer():
    """docs/algorithm.md, "Using the pieces from TorchRL": Collector -> replay buffer -> update."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    env = MovingTargetEnv(n_robots=2, num_envs=16, grid_size=5, seed=0)
    learner = build_learner(config("robots=2").algo, env, seed=0)
    policy = TensorDictSequential(q_value_module(learner.q_table), learner.policy)
    collector = Collector(
        env,
        policy,
        frames_per_batch=16 * 20,
        total_frames=16 * 20 * 5,
        auto_register_policy_transforms=False,
    )
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=256)
    before = learner.q_table.table.detach().clone()
    for batch in collector:  # [B, T] transitions in TorchRL's multi-agent layout
        buffer.extend(batch.reshape(-1))
        sample = buffer.sample()  # [256]
        previous = learner.q_table.table.detach().clone()
        stats = learner.update(sample)
        now = learner.q_table.table.detach()
        # The entries that moved are among the (robot, state, action) the sample updated...
        acting = ~sample["agents", "waiting"]  # [256, n]
        robot = torch.arange(2).expand_as(acting)
        hit = set(
            zip(
                robot[acting].tolist(),
                sample["agents", "observation"][acting].tolist(),
                sample["agents", "action"][acting].tolist(),
                strict=True,
            )
        )
        moved = {tuple(i) for i in (now != previous).nonzero().tolist()}
        assert moved and moved <= hit
        # ... and the diagnostics count each moved entry once, with its change.
        total = (stats["share"] * stats["dq"].abs()).sum()
        assert torch.allclose(total, (now - previous).abs().sum(), rtol=1e-4)
    collector.shutdown()
    table = learner.q_table.table
    assert torch.isfinite(table).all() and (table != before).sum() > 50
    assert isinstance(learner, TabularLearner)
