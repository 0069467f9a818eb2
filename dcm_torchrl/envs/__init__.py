"""Batched TorchRL environments for the paper's forage tasks."""

from dcm_torchrl.envs.base import MultiRobotGridEnv, Transition
from dcm_torchrl.envs.box_pushing import BoxPushingEnv
from dcm_torchrl.envs.moving_target import MovingTargetEnv

#: Registry: config name -> environment class.
ENVS: dict[str, type[MultiRobotGridEnv]] = {
    "moving_target": MovingTargetEnv,
    "box_pushing": BoxPushingEnv,
}

__all__ = [
    "ENVS",
    "BoxPushingEnv",
    "MovingTargetEnv",
    "MultiRobotGridEnv",
    "Transition",
    "make_env",
]


def make_env(
    env_cfg, *, n_robots: int, num_envs: int, device="cpu", seed: int | None = None, n_runs=1
):
    """Builds the environment named by ``env_cfg.name`` from its config dataclass.

    ``num_envs`` counts all environments: ``n_runs`` runs of ``num_envs / n_runs`` each.
    """
    from dataclasses import asdict

    options = asdict(env_cfg)
    name = options.pop("name")
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; choose one of {sorted(ENVS)}")
    return ENVS[name](
        n_robots=n_robots, num_envs=num_envs, device=device, seed=seed, n_runs=n_runs, **options
    )
