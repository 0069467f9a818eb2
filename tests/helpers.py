"""Small builders shared by the tests."""

from __future__ import annotations

import torch

from dcm_torchrl.envs import MovingTargetEnv


def place(env: MovingTargetEnv, position, target, waiting=None, step_count=None) -> None:
    """Puts every environment of ``env`` into a hand-made state.

    ``position`` is ``[B, n, 2]`` (or ``[n, 2]``, broadcast), ``target`` ``[B, 2]`` (or ``[2]``).
    """
    B, n = env.num_envs, env.n_robots
    position = torch.as_tensor(position, dtype=torch.int64).expand(B, n, 2).clone()
    target = torch.as_tensor(target, dtype=torch.int64).expand(B, 2).clone()
    if waiting is None:
        waiting = torch.zeros(B, n, dtype=torch.bool)
    waiting = torch.as_tensor(waiting, dtype=torch.bool).expand(B, n).clone()
    steps = (
        torch.zeros(B, dtype=torch.int64) if step_count is None else torch.full((B,), step_count)
    )
    env.set_env_state(
        {
            "state": {
                "position": position,
                "target": target,
                "waiting": waiting,
                "step_count": steps,
            },
            "rng": env.rng.get_state(),
        }
    )


def actions(*a, num_envs: int = 1) -> torch.Tensor:
    return torch.tensor([list(a)] * num_envs, dtype=torch.int64)


def multirun(sweep_dir, *overrides: str) -> None:
    """Runs ``python train.py -m <overrides>`` for real (a subprocess) into ``sweep_dir``."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    subprocess.run(
        [
            sys.executable,
            "train.py",
            "-m",
            *overrides,
            "progress=false",
            f"hydra.sweep.dir={sweep_dir}",
        ],
        cwd=root,
        check=True,
        timeout=600,
        capture_output=True,
    )
