"""The up-front memory estimate: exact sizes where the shapes say them, refusals that name the
part and its size, no refusal of the configs people run, and no env built to find out."""

from __future__ import annotations

import pytest
import torch
from helpers import config

from dcm_torchrl import memory
from dcm_torchrl.algorithms import build_learner
from dcm_torchrl.envs import ENVS, MultiRobotGridEnv, make_env
from dcm_torchrl.errors import Refused
from dcm_torchrl.memory import DoesNotFit, check_fits, estimate, format_bytes

GiB = 1024**3
#: What the refusal tests assume the machine has, so that they do not depend on it.
AVAILABLE = 16 * GiB


def _learner(cfg):
    """The env and the learner the trainer builds for ``cfg``, after one training step."""
    R = cfg.runs
    env = make_env(cfg.env, n_robots=cfg.robots, num_envs=cfg.num_envs * R, seed=cfg.seed, n_runs=R)
    learner = build_learner(cfg.algo, env, seed=cfg.run_seeds, q=cfg.q)
    env.reset()
    observation, _ = env.observation()
    action = learner.policy.sample(learner.action_values(observation))
    learner.step(env.step_tensors(action, with_positions=learner.reads_positions))  # as trained
    return env, learner


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)


def test_the_table_of_a_small_config_is_the_hand_computed_size():
    # relative observation on a 3 x 3 grid: (2 * 3 - 1)^2 offsets + the holding state
    states, actions, robots = 5**2 + 1, 4, 2
    one_env = estimate(config("env.grid_size=3", "robots=2", "num_envs=1"))
    assert one_env["Q tables"] == robots * states * actions * 4  # float32: 832 bytes
    # More environments per run: the update's per-entry counts are a second table; each run
    # has its own tables.
    runs = estimate(config("env.grid_size=3", "robots=2", "num_envs=4", "runs=3"))
    assert runs["Q tables"] == 3 * 2 * robots * states * actions * 4


@pytest.mark.parametrize(
    "overrides",
    [
        ["robots=3", "num_envs=4"],
        ["robots=2", "num_envs=1", "runs=3"],
        ["env=box_pushing", "num_envs=4"],  # its preset: hysteresis, a third table-sized buffer
        ["env.observation=absolute", "env.grid_size=4", "robots=2", "runs=2"],
    ],
)
def test_the_table_estimate_is_what_the_learner_allocates(overrides):
    cfg = config(*overrides)
    _, learner = _learner(cfg)
    update = learner.update_rule
    allocated = _nbytes([learner.q_table.table, update._counts, update._sums])
    assert estimate(cfg)["Q tables"] == allocated


@pytest.mark.parametrize(
    "overrides",
    [
        ["q=mlp", "robots=3", "num_envs=4", "q.buffer_size=512"],
        ["q=mlp", "robots=2", "num_envs=4", "runs=2", "q.buffer_size=256"],
        ["q=mlp", "env=box_pushing", "algo=iql", "num_envs=4", "q.buffer_size=256"],
        ["q=mlp", "env.encoding=index", "num_envs=4", "q.buffer_size=256"],
        ["q=mlp", "q.share_params=false", "q.depth=1", "robots=3", "num_envs=4"],
        ["q=mlp", "algo.correlation=neighbors", "num_envs=4", "q.buffer_size=256"],  # positions
    ],
)
def test_the_network_estimates_are_what_the_learner_allocates(overrides):
    cfg = config(*overrides)
    _, learner = _learner(cfg)
    parts = estimate(cfg)
    storage = learner.buffer.storage._storage  # allocated whole at the first write
    assert parts["replay buffer"] == _nbytes(storage.values(True, True))
    weights = _nbytes(learner.q_network.parameters())
    assert parts["Q networks"] == memory.NETWORK_COPIES * weights


@pytest.mark.parametrize(
    "env_cfg",
    [
        {"name": "moving_target", "grid_size": 7},
        {"name": "moving_target", "grid_size": 4, "observation": "absolute"},
        {"name": "box_pushing"},
        {"name": "box_pushing", "layout": "S..#\n....\n.#.E"},
    ],
)
def test_the_counts_are_the_built_envs(env_cfg):
    env_class = ENVS[env_cfg["name"]]
    task = env_class.Config(**{k: v for k, v in env_cfg.items() if k != "name"})
    env = env_class(task, n_robots=2, num_envs=2)
    assert env_class.count_states(task) == env.n_states
    features = env_class(task, n_robots=2, num_envs=2, encoding="features")
    assert env_class.count_features(task) == features.n_features


def test_the_estimate_builds_no_env(monkeypatch):
    """The check must be cheap: an env with a billion environments allocates gigabytes."""

    def refuse(*args, **kwargs):
        raise AssertionError("the estimate built an env")

    monkeypatch.setattr(MultiRobotGridEnv, "__init__", refuse)
    cfg = config("num_envs=1000000000")
    assert estimate(cfg)["environments"] >= 1_000_000_000 * 8 * memory.ROBOT_BYTES
    with pytest.raises(DoesNotFit):
        check_fits(cfg, available=AVAILABLE)


def test_a_huge_grid_is_refused_naming_the_tables():
    cfg = config("env.grid_size=10000")  # 8 robots, relative observation
    states = (2 * 10000 - 1) ** 2 + 1
    tables = 2 * 8 * states * 4 * 4  # the tables and the update's counts, float32
    assert estimate(cfg)["Q tables"] == tables  # 95.4 GiB
    with pytest.raises(ValueError) as refused:
        check_fits(cfg, available=AVAILABLE)
    message = str(refused.value)
    # a ValueError, and one that train.py prints as one line (exit status 2), no traceback
    assert isinstance(refused.value, DoesNotFit) and isinstance(refused.value, Refused)
    assert "\n" not in message
    assert f"Q tables {format_bytes(tables)} " in message
    assert "env.grid_size=10000" in message and f"{states:,} states" in message
    assert "16.0 GiB available on cpu" in message and "reduce env.grid_size" in message


def test_a_billion_environments_are_refused_naming_them():
    cfg = config("num_envs=1000000000")
    environments = estimate(cfg)["environments"]
    with pytest.raises(DoesNotFit) as refused:
        check_fits(cfg, available=AVAILABLE)
    message = str(refused.value)
    assert f"environments {format_bytes(environments)} (num_envs=1000000000" in message
    assert "TiB" in message and message.endswith("reduce num_envs, runs or robots")


def test_a_one_hot_network_on_a_large_grid_is_refused_naming_its_activations():
    cfg = config("q=mlp", "env.encoding=index", "env.observation=absolute", "env.grid_size=30")
    with pytest.raises(DoesNotFit, match=r"network activations \d+\.\d GiB"):
        check_fits(cfg, available=AVAILABLE)


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["env=box_pushing"],
        ["env=box_pushing_rooms"],
        ["env=box_pushing", "preset=paper"],
        ["runs=1024", "num_envs=1"],
        ["runs=1024", "num_envs=1", "eval_interval=0", "log_runs=aggregate"],
        ["q=mlp"],
        ["q=mlp", "env.observation=absolute", "runs=5"],
        ["q=mlp", "env=box_pushing", "algo=iql"],
        ["q=mlp", "env.encoding=index"],
        ["algo=reference"],
        ["algo.correlation=neighbors"],
        ["num_envs=16384"],
        *(["robots=8", f"env.grid_size={g}"] for g in (10, 20, 30)),
        ["env.observation=absolute", "env.grid_size=20"],
    ],
)
def test_the_configs_people_run_fit(overrides):
    check_fits(config(*overrides), available=AVAILABLE)


def test_unknown_memory_skips_the_check(monkeypatch):
    monkeypatch.setattr(memory, "available_memory", lambda device: None)
    check_fits(config("env.grid_size=10000"))  # nothing to compare with: no refusal


def test_an_env_that_cannot_count_its_states_is_not_checked(monkeypatch):
    def unknown(cls, config):
        raise NotImplementedError

    monkeypatch.setattr(ENVS["moving_target"], "count_states", classmethod(unknown))
    check_fits(config("env.grid_size=10000"), available=AVAILABLE)  # no refusal, no crash


def test_the_memory_available_is_read():
    available = memory.available_memory("cpu")
    assert available is None or available > 0
    if torch.cuda.is_available():
        assert memory.available_memory("cuda") > 0
    assert memory.available_memory("meta") is None


def test_sizes_are_written_in_binary_units():
    assert format_bytes(512) == "512 B"
    assert format_bytes(1536) == "1.5 KiB"
    assert format_bytes(160 * GiB) == "160.0 GiB"
    assert format_bytes(3 * 1024**4) == "3.0 TiB"
