"""What every environment of the package promises, checked on each of them."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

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
