"""``compile=true``: the fused training step must train exactly like the eager one.

The eager step is the reference. Each case compiles once (tens of seconds on a small CPU), so
there are two: the shared learner with duplicate entries (the custom scatter op) on the moving
target, with more samples than table rows (the configuration the benchmark's test compiles too), and a grid (``grid.*``) of independent runs of one environment each (run offsets, the
in-graph store, per-run epsilons and hysteresis rates) on box pushing with an annealed epsilon,
which also checks that changing exploration values do not recompile.
"""

from __future__ import annotations

import pytest
import torch
import torch._dynamo
from helpers import config

from dcm_torchrl.trainer import Trainer


@pytest.mark.parametrize(
    "overrides",
    [
        # the configuration tests/test_bench.py times compiled (B = 400, n = 2, the paper's
        # constant settings), so that with a cold inductor cache one of the two compiles
        # is a cache hit; 800 samples against 724 table rows: the per-row paths of acting
        # (Boltzmann's weights) and bootstrapping (V_j) are the ones fused
        ["env=moving_target", "robots=2", "num_envs=400", "algo=dcm", "preset=paper"],
        [
            "env=box_pushing",
            "robots=2",
            "num_envs=1",
            "runs=3",
            "algo=hysteretic",
            "algo.exploration=epsilon_greedy",
            "algo.epsilon_final=0.05",
            "algo.anneal_steps=40",
            # a grid: per-run epsilons and hysteresis rates, 2 x 2 points x 3 seeds
            "grid.algo.epsilon=[1.0,0.5]",
            "grid.algo.beta=[0.1,0.5]",
        ],
    ],
)
def test_compiled_step_trains_exactly_like_the_eager_step(overrides):
    common = [*overrides, "total_steps=60", "log_interval=20", "eval_interval=0"]
    eager = Trainer(config(*common))
    torch._dynamo.reset()
    compiled = Trainer(config(*common, "compile=true"))
    eager.train()
    with torch._dynamo.config.patch(error_on_recompile=True):
        compiled.train()
    assert torch.equal(compiled.learner.q_table.table, eager.learner.q_table.table)
    assert compiled.learner.q_table.table.abs().sum() > 0
    for key, value in eager.env.state.items():
        assert torch.equal(compiled.env.state[key], value), key
    assert compiled.env.rng.counter == eager.env.rng.counter
    assert compiled.learner.policy.rng.counter == eager.learner.policy.rng.counter
    perf = ("steps_per_second", "agent_steps_per_second")
    assert _curves(compiled.history, perf) == _curves(eager.history, perf)


def _curves(history, leave_out):
    """The learning curves, NaN (a window without data) as None so that equal means equal."""
    return {
        k: [None if v != v else v for v in values]
        for k, values in history.items()
        if k not in leave_out
    }


def test_many_compiled_trainers_in_one_process(monkeypatch):
    """A sweep builds a Trainer per configuration; Dynamo's limit of compiled versions per code
    object (8, lowered to 2 here so that three Trainers cross it) must not stop the next one
    (traced with the eager backend here: the limit is Dynamo's)."""
    compile_ = torch.compile
    eager_backend = lambda fn, **kw: compile_(fn, backend="eager", **kw)  # noqa: E731
    monkeypatch.setattr(torch, "compile", eager_backend)
    monkeypatch.setattr(torch._dynamo.config, "recompile_limit", 2)
    for robots in range(1, 4):  # three shapes, three versions of joint_step
        trainer = Trainer(config(f"robots={robots}", "num_envs=2", "compile=true"))
        trainer.train_step()
