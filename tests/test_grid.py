"""A sweep as one batched run (``grid.*``, dcm_torchrl/grid.py): every (point, seed) of a grid is
the run it would be alone, logs where that run would, and the keys that cannot vary are refused.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dcm_torchrl.compose import compose_config
from dcm_torchrl.errors import ConfigError
from dcm_torchrl.grid import GRID_KEYS, flat_grid, grid_points
from dcm_torchrl.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
SHORT = [
    "robots=3",
    "total_steps=120",
    "log_interval=30",
    "eval_interval=60",
    "eval_steps=20",
    "eval_envs=4",
    "env.max_steps=30",  # an evaluation plays the episodes it started to their end: short ones
    "progress=false",
]


def _curves(history: dict) -> dict:
    """A learning curve without its timings, NaN made comparable."""
    return {
        k: ["nan" if isinstance(x, float) and math.isnan(x) else x for x in v]
        for k, v in history.items()
        if "per_second" not in k
    }


def _point_line(point: dict) -> list[str]:
    return [f"{k}={'null' if v is None else v}" for k, v in point.items()]


# Each case: a grid over what its learner can vary, with the default schedules of its preset
# (the moving-target DCM default anneals its temperature and decays its step size).
CASES = {
    "dcm alpha x correlation (4 envs a run)": [
        "num_envs=4",
        "grid.algo.alpha=[0.3,0.9]",
        "grid.algo.correlation=[uniform,identity,self]",
        "grid.algo.self_weight=[0.7]",
    ],
    "hysteretic gamma x beta, one env a run": [
        "num_envs=1",
        "algo=iql",
        "grid.algo.gamma=[0.5,0.9]",
        "grid.algo.beta=[null,0.2]",
    ],
    "hysteretic beta, shared entries": ["num_envs=4", "algo=iql", "grid.algo.beta=[null,0.2]"],
    "vdn gamma x temperature": [
        "num_envs=4",
        "algo=vdn",
        "grid.algo.gamma=[0.6,0.9]",
        "grid.algo.temperature=[0.5,2.0]",
    ],
    "epsilon-greedy schedules": [
        "num_envs=2",
        "algo.exploration=epsilon_greedy",
        "algo.anneal_steps=80",
        "grid.algo.epsilon=[0.05,0.4]",
        "grid.algo.epsilon_final=[0.01]",
        "grid.algo.alpha_final=[0.2,0.05]",
        "algo.alpha_anneal_steps=100",
    ],
}


@pytest.mark.parametrize("case", list(CASES))
def test_every_run_of_a_grid_is_the_run_trained_alone(case):
    overrides = [*SHORT, *CASES[case], "runs=2", "seed=3"]
    grid = Trainer(compose_config(overrides).config)
    grid.train()
    tables = grid.learner.q_table.run_tables()  # [R, n, S, A]
    points = grid.points
    assert grid.n_runs == 2 * len(points) >= 4
    base = [o for o in overrides if not o.startswith(("grid.", "runs=", "seed="))]
    for r in range(1, grid.n_runs, 2):  # each point's second seed (seed 4: the offset counts)
        point, seed = points[r // 2], 3 + r % 2
        alone = Trainer(compose_config([*base, *_point_line(point), f"seed={seed}"]).config)
        alone.train()
        assert torch.equal(alone.learner.q_table.table, tables[r]), (case, point, seed)
        assert _curves(alone.history) == _curves(grid.histories[r])
        assert _curves(alone.eval_history) == _curves(grid.eval_histories[r])
        assert alone._config_dict() == grid._config_dict(r)  # the config of the run alone


def test_points_are_the_product_of_the_values_first_key_outermost():
    flat = flat_grid({"algo": {"alpha": [0.1, 0.5], "correlation": ["uniform", "identity"]}})
    assert grid_points(flat) == [
        {"algo.alpha": 0.1, "algo.correlation": "uniform"},
        {"algo.alpha": 0.1, "algo.correlation": "identity"},
        {"algo.alpha": 0.5, "algo.correlation": "uniform"},
        {"algo.alpha": 0.5, "algo.correlation": "identity"},
    ]
    assert grid_points({}) == [{}]
    cfg = compose_config(["grid.algo.alpha=[0.1,0.5,0.9]", "grid.algo.gamma=0.8", "runs=10"])
    assert cfg.config.total_runs == 30 and len(cfg.config.points) == 3


@pytest.mark.parametrize(
    "override, message",
    [
        (
            "grid.robots=[2,4]",
            "grid.robots cannot vary inside one batched run: it changes the shapes",
        ),
        ("grid.env.grid_size=[5,10]", "grid.env.grid_size cannot vary"),
        ("grid.num_envs=[1,4]", "grid.num_envs cannot vary"),
        ("grid.seed=[1,2]", "the seeds of a grid are runs=<R>"),
        ("grid.algo.waiting=[frozen,learn]", "the waiting mode chooses a code path"),
        ("grid.algo.radius=[1,2]", "correlation=neighbors is dynamic"),
        ("grid.algo.correlation=[uniform,neighbors]", "grid.algo.correlation=neighbors is not"),
        ("grid.algo.alpha=[0.5,1.5]", "grid point algo.alpha=1.5: algo.alpha=1.5 is not allowed"),
        ("grid.algo.alpha=[]", "grid.algo.alpha has no values"),
    ],
)
def test_keys_that_cannot_vary_are_refused_naming_why(override, message):
    with pytest.raises(ConfigError) as error:
        compose_config([override])
    assert message in str(error.value)
    if "cannot vary" in message:
        assert ", ".join(GRID_KEYS) in str(error.value)  # what may vary, named


def test_a_grid_refuses_what_it_cannot_log_or_learn_that_way():
    with pytest.raises(ConfigError, match="log_runs=aggregate is not allowed with grid"):
        compose_config(["grid.algo.alpha=[0.1,0.5]", "runs=2", "log_runs=aggregate"])
    with pytest.raises(ConfigError, match="algo=iql has no correlation"):
        compose_config(["algo=iql", "grid.algo.correlation=[uniform,identity]"])
    with pytest.raises(ConfigError, match="q=mlp learns with Adam"):
        compose_config(["q=mlp", "grid.algo.gamma=[0.5,0.9]"])


def _train(cwd: Path, *overrides: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *overrides],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_train_py_lays_each_point_out_as_its_own_job(tmp_path):
    """``python train.py grid...`` writes each (point, seed) where ``python train.py <the
    point's overrides>`` writes it, with the same config.yaml, .hydra/ record and curves, and
    leaves no directory of its own; compare.py reads the points as variants."""
    common = [*SHORT, "num_envs=2", "runs=2"]
    (tmp_path / "grid").mkdir()
    (tmp_path / "alone").mkdir()
    _train(tmp_path / "grid", *common, "grid.algo.alpha=[0.3,0.9]", "grid.algo.gamma=[0.8]")
    root = Path("runs/moving_target/robots_3/dcm")
    variants = sorted(p.name for p in (tmp_path / "grid" / root).iterdir())
    assert variants == [
        f"algo.alpha={a},algo.gamma=0.8,env.max_steps=30,eval_envs=4,eval_interval=60,eval_steps=20,"
        "log_interval=30,num_envs=2,total_steps=120"
        for a in ("0.3", "0.9")
    ]  # no directory named after the grid.* overrides is left
    _train(tmp_path / "alone", *common, "algo.alpha=0.9", "algo.gamma=0.8")
    for seed in (0, 1):
        leaf = root / variants[1] / f"seed_{seed}"
        grid_dir, alone_dir = tmp_path / "grid" / leaf, tmp_path / "alone" / leaf
        assert alone_dir.is_dir()
        for name in ("config.yaml", *([".hydra/overrides.yaml"] if seed == 0 else [])):
            assert (grid_dir / name).read_text() == (alone_dir / name).read_text(), name
        grid_summary, alone_summary = (
            json.loads((d / "summary.json").read_text()) for d in (grid_dir, alone_dir)
        )
        for key in ("variant", "seed", "config", "final"):
            assert grid_summary[key] == alone_summary[key], key
    config = (
        tmp_path / "grid" / root / variants[0] / "seed_0" / ".hydra" / "config.yaml"
    ).read_text()
    assert "alpha: 0.3" in config and "grid: {}" in config
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "compare.py"), str(root)],
        cwd=tmp_path / "grid",
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("| moving_target | 3 | dcm[algo.alpha=") == 2


def test_a_resumed_grid_continues_every_run_bit_for_bit(tmp_path):
    # preset=paper: constant schedules (the default's are fitted to total_steps, changed here)
    overrides = [
        "preset=paper",
        *SHORT,
        "num_envs=2",
        "runs=2",
        "grid.algo.alpha=[0.3,0.9]",
        "checkpoint_interval=60",
    ]
    whole = Trainer(compose_config(overrides).config)
    whole.train(run_dir=tmp_path / "whole" / "seed_0")
    first = Trainer(compose_config([*overrides, "total_steps=60"]).config)
    first.train(run_dir=tmp_path / "split" / "seed_0")
    resumed = Trainer.from_checkpoint(first.dirs[0], total_steps=120)
    resumed.train()
    assert resumed.dirs == first.dirs  # the points' own directories, as they started
    assert torch.equal(resumed.learner.q_table.table, whole.learner.q_table.table)
    for r in range(whole.n_runs):
        assert _curves(resumed.histories[r]) == _curves(whole.histories[r])
