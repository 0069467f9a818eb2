"""What every environment of the package promises, checked on each of them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from helpers import place

from dcm_torchrl.envs import BoxPushingEnv, MovingTargetEnv

SMALL_MAP = """
S..#
....
.#.E
"""

ENVS = {
    "moving_target": lambda seed: MovingTargetEnv(n_robots=3, num_envs=16, max_steps=20, seed=seed),
    "box_pushing": lambda seed: BoxPushingEnv(
        n_robots=2, num_envs=8, layout=SMALL_MAP, max_steps=30, seed=seed
    ),
}


@pytest.mark.parametrize("name", sorted(ENVS))
def test_lean_path_matches_torchrl_step_and_maybe_reset(name):
    """The trainer's tensor path and TorchRL's public API produce identical transitions."""
    lean, public = ENVS[name](9), ENVS[name](9)
    B, n, T = lean.num_envs, lean.n_robots, 300
    actions = torch.randint(0, 4, (T, B, n), generator=torch.Generator().manual_seed(0))
    lean.reset()
    td = public.reset()
    for k in range(T):
        obs, _ = lean.observation()
        assert torch.equal(obs, td["agents", "observation"])
        t = lean.step_tensors(actions[k])
        lean.reset_finished(t.terminated | t.truncated)
        td["agents", "action"] = actions[k]
        out, td = public.step_and_maybe_reset(td)
        assert torch.equal(t.reward, out["next", "agents", "reward"].squeeze(-1))
        assert torch.equal(t.next_observation, out["next", "agents", "observation"])
        assert torch.equal(t.terminated, out["next", "terminated"].squeeze(-1))
        assert torch.equal(t.truncated, out["next", "truncated"].squeeze(-1))


class _SpawnWithoutRows(MovingTargetEnv):
    """A task written before ``_spawn`` took ``rows``: it keeps the reset of every row."""

    def _spawn(self):
        return super()._spawn()


RESTART_ENVS = {
    **ENVS,
    "box_pushing_redraw": lambda seed: BoxPushingEnv(
        n_robots=2, num_envs=8, layout=SMALL_MAP, max_steps=30, seed=seed, redraw_box=True
    ),
    "moving_target_features": lambda seed: MovingTargetEnv(
        n_robots=3, num_envs=16, max_steps=20, seed=seed, encoding="features"
    ),
    "spawn_without_rows": lambda seed: _SpawnWithoutRows(
        n_robots=3, num_envs=16, max_steps=20, seed=seed
    ),
}


@pytest.mark.parametrize("name", sorted(ENVS))
@pytest.mark.parametrize("bad", [-1, 4, 7])
def test_an_action_outside_the_moves_is_refused_by_name_and_changes_nothing(name, bad):
    """The moving target moves by lookup, where an action of 7 would read the next cell's
    entry instead of failing: both paths refuse it, before anything moves."""
    lean, public = ENVS[name](9), ENVS[name](9)
    lean.reset()
    td = public.reset()
    before = {k: v.clone() for k, v in lean.state.items()}
    action = torch.zeros(lean.num_envs, lean.n_robots, dtype=torch.int64)
    action[-1, -1] = bad
    with pytest.raises(ValueError, match=rf"action {bad} is not one of 0..3 \(up, down"):
        lean.step_tensors(action)
    assert all(torch.equal(lean.state[k], v) for k, v in before.items())
    assert lean.rng.counter == public.rng.counter
    td["agents", "action"] = action
    with pytest.raises(ValueError, match=rf"action {bad} is not one of"):
        public.step(td)


def test_unchecked_bad_actions_stay_in_the_robots_own_cell(monkeypatch):
    """Where actions are not checked (a GPU, a compiled step), the moving target clamps them to
    its move table: a holder stays whatever it is given, 4 and above are "stay", and no robot
    reads another cell's entry. A float action is refused everywhere by its dtype."""
    import dcm_torchrl.envs.base as base
    import dcm_torchrl.envs.moving_target as moving_target

    env = MovingTargetEnv(n_robots=3, num_envs=1, target_moves=False, grid_size=4, seed=0)
    env.reset()
    place(env, [[1, 1], [2, 2], [3, 0]], target=[1, 1], waiting=[True, False, False])  # 0 holds
    with pytest.raises(TypeError, match="integer move indices, got dtype torch.float32"):
        env.step_tensors(torch.zeros(1, 3))
    for module in (base, moving_target):
        monkeypatch.setattr(module, "host_read_is_free", lambda device: False)
    env.step_tensors(torch.tensor([[5, 7, -1]]))
    assert env.state["position"][0].tolist() == [[1, 1], [2, 2], [2, 0]]  # stay, stay, up


@pytest.mark.parametrize("name", sorted(RESTART_ENVS))
def test_restarting_only_the_done_rows_equals_restarting_where_done(name, monkeypatch):
    """Eager on a CPU a partial reset draws, writes and observes only the environments that
    restart (``_spawn(rows)``); a compiled step or a GPU restarts "where done" over all of
    them. Both give the same states and observations, step for step."""
    from dcm_torchrl.envs import base

    rows_env, where_env = RESTART_ENVS[name](4), RESTART_ENVS[name](4)
    assert rows_env._spawn_takes_rows == (name != "spawn_without_rows")
    B, n, T = rows_env.num_envs, rows_env.n_robots, 200
    actions = torch.randint(0, 4, (T, B, n), generator=torch.Generator().manual_seed(1))
    rows_env.reset(), where_env.reset()
    restarted = 0
    for k in range(T):
        t_rows = rows_env.step_tensors(actions[k])
        t_where = where_env.step_tensors(actions[k])
        done = t_rows.terminated | t_rows.truncated
        assert torch.equal(done, t_where.terminated | t_where.truncated)
        restarted += int(done.sum())
        rows_env.reset_finished(done)
        with monkeypatch.context() as m:  # what a graph or a GPU does
            m.setattr(base, "host_read_is_free", lambda device: False)
            where_env.reset_finished(done)
        for key, value in where_env.state.items():
            assert torch.equal(rows_env.state[key], value), (k, key)
        assert torch.equal(rows_env.observation()[0], where_env.observation()[0])
    assert 0 < restarted < T * B  # partial resets happened, and not only full ones


@pytest.mark.parametrize("env_class", [MovingTargetEnv, BoxPushingEnv])
def test_task_options_are_the_config_dataclass(env_class):
    """An env's options are its Config's fields, validated by it, given as keywords or as the
    dataclass; both ways build the same env."""
    fields = {f.name for f in dataclasses.fields(env_class.Config)} - {"name"}
    assert fields and fields <= set(vars(env_class.Config()))
    by_keyword = env_class(n_robots=2, num_envs=4, seed=3, max_steps=7)
    by_config = env_class(
        dataclasses.replace(env_class.Config(), max_steps=7), n_robots=2, num_envs=4, seed=3
    )
    assert by_keyword.config == by_config.config and by_keyword.max_steps == 7
    a, b = by_keyword.reset(), by_config.reset()
    assert torch.equal(a["agents", "observation"], b["agents", "observation"])
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['max_step'\]"):
        env_class(max_step=7)
    with pytest.raises(ValueError, match="env.max_steps=0 is not allowed"):
        env_class(max_steps=0)


def test_env_options_and_yaml_agree():
    """conf/env/*.yaml set exactly the fields of the env configs (nothing copied by hand)."""
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[1] / "conf" / "env"
    for name, env_class in (("moving_target", MovingTargetEnv), ("box_pushing", BoxPushingEnv)):
        yaml = OmegaConf.load(conf / f"{name}.yaml")
        keys = set(yaml) - {"defaults"}
        fields = {f.name for f in dataclasses.fields(env_class.Config)} - {"name"}
        assert keys <= fields, keys - fields
        for key in keys:  # the YAML shows the defaults (a map without its leading newline)
            default = getattr(env_class.Config(), key)
            value = yaml[key]
            if isinstance(default, str):
                value, default = value.strip(), default.strip()
            assert value == default, key


FEATURE_ENVS = {
    "moving_target/relative": lambda **kw: MovingTargetEnv(
        n_robots=3, num_envs=16, max_steps=20, grid_size=5, **kw
    ),
    "moving_target/absolute": lambda **kw: MovingTargetEnv(
        n_robots=3, num_envs=16, max_steps=20, grid_size=5, observation="absolute", **kw
    ),
    "box_pushing": lambda **kw: BoxPushingEnv(
        n_robots=2, num_envs=8, layout=SMALL_MAP, max_steps=30, **kw
    ),
}


def _index_from_features(env, features: torch.Tensor) -> torch.Tensor:
    """The state index that a feature vector encodes, decoded by hand from the documented layout."""
    if isinstance(env, MovingTargetEnv):
        G = env.grid_size
        coords = torch.round(features[..., :-1] * (G - 1)).long()
        holding = features[..., -1].bool()
        if env.observation_mode == "absolute":  # the offset is the difference of the cells
            difference = (coords[..., 2:4] - coords[..., 0:2]).masked_fill(holding[..., None], 0)
            assert torch.equal(coords[..., 4:6], difference)
        if env.observation_mode == "relative":
            offset = coords + (G - 1)
            index = offset[..., 0] * (2 * G - 1) + offset[..., 1]
        else:
            own = coords[..., 0] * G + coords[..., 1]
            index = own * G * G + coords[..., 2] * G + coords[..., 3]
        return index.masked_fill(holding, env.holding_state)
    H, W = env.height, env.width
    row = torch.round(features[..., 0] * (H - 1)).long()
    col = torch.round(features[..., 1] * (W - 1)).long()
    own = row * W + col
    searching, pushing, waiting = features[..., 6:9].bool().unbind(-1)
    index = torch.where(pushing, env.n_cells + own, own)  # pushing robots stand on the box
    assert torch.equal(searching | pushing | waiting, torch.ones_like(searching))
    return index.masked_fill(waiting, env.waiting_state)


@pytest.mark.parametrize("name", sorted(FEATURE_ENVS))
def test_features_encode_the_same_local_state_as_the_index(name):
    """encoding=features: a valid TorchRL env whose features are inside their spec, decode to
    the state index (nothing lost, nothing added to what a robot sees, but the box task's
    documented extras), and leave the dynamics unchanged."""
    from torchrl.envs.utils import check_env_specs

    check_env_specs(FEATURE_ENVS[name](encoding="features", seed=4))
    features_env = FEATURE_ENVS[name](encoding="features", seed=4)
    index_env = FEATURE_ENVS[name](seed=4)
    spec = features_env.full_observation_spec["agents", "observation"]
    assert spec.dtype == torch.float32 and spec.shape[-1] == features_env.n_features
    B, n = features_env.num_envs, features_env.n_robots
    actions = torch.randint(0, 4, (200, B, n), generator=torch.Generator().manual_seed(1))
    features_env.reset()
    index_env.reset()
    for action in actions:
        features, _ = features_env.observation()
        assert spec.is_in(features)
        index = index_env.observation()[0]
        assert torch.equal(features_env.state_index(), index)
        assert torch.equal(_index_from_features(features_env, features), index)
        a, b = features_env.step_tensors(action), index_env.step_tensors(action)
        assert torch.equal(a.reward, b.reward) and torch.equal(a.terminated, b.terminated)
        for env, t in ((features_env, a), (index_env, b)):
            env.reset_finished(t.terminated | t.truncated)


def test_box_features_show_the_walls_around_the_robot():
    """The local wall view: 1 for every neighbour cell that is a wall or off the grid."""
    env = BoxPushingEnv(n_robots=2, num_envs=1, layout=SMALL_MAP, encoding="features", seed=0)
    env.reset()
    view = env.observation()[0][0, 0, 9:]  # both robots start on S, the corner (0, 0)
    # row-major neighbours of (0, 0): three above, left, right (free), below-left, below, below-right
    assert view.tolist() == [1, 1, 1, 1, 0, 1, 0, 0]
    # cell (1, 2): above-right (0, 3) is a wall, below-left (2, 1) is a wall
    assert env.wall_view[1 * 4 + 2].tolist() == [0, 0, 1, 0, 0, 1, 0, 0]


def test_a_bad_encoding_names_the_choices():
    with pytest.raises(ValueError, match=r"env.encoding='onehot' is not allowed; choose one of"):
        MovingTargetEnv(encoding="onehot")
