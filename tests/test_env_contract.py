"""What every environment of the package promises, checked on each of them."""

from __future__ import annotations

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
