"""Issue 12: property-based tests over random valid configurations.

Hypothesis draws the task (moving target on a random grid, or box pushing on a random map),
robots, batch size, independent runs, seed, algorithm and Q function. For each, a short training
must keep the env's invariants, keep its tables finite and its runs independent of one another,
and a checkpoint taken half-way must resume into exactly the run trained in one go.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import config
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from test_checkpoints import curves, signal_at

from dcm_torchrl.envs.layout import box_candidates, parse_layout
from dcm_torchrl.signals import Interrupted
from dcm_torchrl.trainer import Trainer


@st.composite
def layouts(draw) -> str:
    """A map of 2-6 x 2-6 cells with random walls, one S and one E, that has a box cell."""
    height, width = draw(st.integers(2, 6)), draw(st.integers(2, 6))
    cells = draw(st.lists(st.sampled_from("..#"), min_size=height * width, max_size=height * width))
    start, exit_ = draw(
        st.lists(st.integers(0, height * width - 1), min_size=2, max_size=2, unique=True)
    )
    cells[start], cells[exit_] = "S", "E"
    text = "\n".join("".join(cells[r * width : (r + 1) * width]) for r in range(height))
    try:
        box_candidates(parse_layout(text))
    except ValueError:  # no cell the box can use: not a valid map
        assume(False)
    return text


@st.composite
def train_configs(draw):
    task = draw(st.sampled_from(["moving_target", "box_pushing"]))
    algo = draw(st.sampled_from(["dcm", "iql", "vdn", "hysteretic"]))
    neural = draw(st.booleans()) and algo != "hysteretic"  # hysteresis is a tabular step size
    overrides = [
        f"env={task}",
        f"algo={algo}",
        f"robots={draw(st.integers(1, 4))}",
        f"num_envs={draw(st.integers(1, 6))}",
        f"runs={draw(st.integers(1, 3))}",
        f"seed={draw(st.integers(0, 2**31 - 1))}",
        "total_steps=40",
        "log_interval=10",
        f"eval_interval={draw(st.sampled_from([0, 20]))}",
        "eval_steps=15",
        "eval_envs=2",
        "checkpoint_interval=15",
    ]
    if task == "moving_target":
        overrides.append(f"env.grid_size={draw(st.integers(2, 7))}")
        # episodes that end within the run, and evaluations (played to the end of their
        # episodes) that stay short
        overrides.append(f"env.max_steps={draw(st.integers(3, 30))}")
        overrides.append(f"env.observation={draw(st.sampled_from(['relative', 'absolute']))}")
    if neural:
        # (algo.beta: the box task's presets learn with hysteresis, a tabular step size)
        overrides += ["q=mlp", "q.num_cells=8", "q.learning_starts=8", "q.batch_size=8",
                      "algo.beta=null"]  # fmt: skip
    cfg = config(*overrides)
    if task == "box_pushing":
        cfg.env = dataclasses.replace(cfg.env, layout=draw(layouts()), max_steps=15)
    return cfg


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(cfg=train_configs(), stop_at=st.integers(1, 39))
def test_random_configs_train_checkpoint_and_resume(tmp_path_factory, cfg, stop_at):
    tmp = tmp_path_factory.mktemp("run")
    alone = Trainer(cfg)
    alone.train(tmp / "alone")
    assert alone.learner.finite_runs().all() or cfg.algo.name == "vdn"  # VDN may diverge
    env = alone.env
    position = env.state["position"]  # [B, n, 2]
    assert ((position >= 0) & (position < torch.tensor([env.height, env.width]))).all()
    assert (env.state["step_count"] < env.max_steps).all()

    stopped = signal_at(Trainer(cfg), stop_at)
    with pytest.raises(Interrupted):
        stopped.train(tmp / "stopped")
    first = f"seed_{cfg.seed}" if cfg.runs > 1 else "."
    resumed = Trainer.from_checkpoint(tmp / "stopped" / first)
    resumed.train()
    for key, value in alone.learner.state_dict().items():
        assert torch.equal(resumed.learner.state_dict()[key], value), key
    for a, b in zip(alone.summaries, resumed.summaries, strict=True):
        assert curves(a["history"]) == curves(b["history"])
        assert curves(a["eval_history"]) == curves(b["eval_history"])
