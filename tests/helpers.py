"""Small builders shared by the tests."""

from __future__ import annotations

import importlib
import logging
import os
import sys
from pathlib import Path

import torch

from dcm_torchrl.envs import MovingTargetEnv

ROOT = Path(__file__).resolve().parents[1]


def config(*overrides: str):
    """The validated config of ``python train.py progress=false <overrides>``."""
    from dcm_torchrl.compose import compose_config

    return compose_config(["progress=false", *overrides]).config


def load_script(name: str):
    """Imports ``scripts/<name>.py`` as the module ``<name>`` (its ``main(argv)`` runs in this
    process); importable by name, so that a spawned worker process can unpickle its functions."""
    scripts = str(ROOT / "scripts")
    if scripts not in sys.path:
        sys.path.append(scripts)
    return importlib.import_module(name)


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


def registered(group: str) -> list[str]:
    """The names whose schema the package registers in ``group`` (``env``, ``algo``)."""
    from hydra.core.config_store import ConfigStore

    from dcm_torchrl.compose import register_configs

    register_configs()
    suffix = "_schema.yaml"
    return sorted(
        n[: -len(suffix)] for n in ConfigStore.instance().list(group) if n.endswith(suffix)
    )


def train_py_in_process(monkeypatch):
    """The ``train_py`` fixture's runner (for module-scoped fixtures too, with
    ``pytest.MonkeyPatch.context()``)."""
    from hydra.core.global_hydra import GlobalHydra

    from dcm_torchrl.train import main

    root = logging.getLogger()

    def run(*args: str, cwd: str | os.PathLike | None = None) -> None:
        monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
        monkeypatch.setattr(sys, "argv", ["train.py", *map(str, args)])
        if cwd is not None:
            monkeypatch.chdir(cwd)
        handlers, level = root.handlers[:], root.level
        try:
            main()
        finally:
            GlobalHydra.instance().clear()
            for handler in root.handlers:
                if handler not in handlers:
                    handler.close()
            root.handlers[:] = handlers
            root.setLevel(level)

    return run
