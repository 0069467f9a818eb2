"""Batched TorchRL environments for the paper's forage tasks."""

from dcm_torchrl.envs.base import MultiRobotGridEnv
from dcm_torchrl.envs.box_pushing import BoxPushingConfig, BoxPushingEnv
from dcm_torchrl.envs.moving_target import MovingTargetConfig, MovingTargetEnv

#: Registry: config name -> environment class.
ENVS: dict[str, type[MultiRobotGridEnv]] = {
    "moving_target": MovingTargetEnv,
    "box_pushing": BoxPushingEnv,
}

__all__ = [
    "ENVS",
    "BoxPushingConfig",
    "BoxPushingEnv",
    "MovingTargetConfig",
    "MovingTargetEnv",
    "MultiRobotGridEnv",
    "make_env",
]


def make_env(
    env_cfg, *, n_robots: int, num_envs: int, device="cpu", seed: int | None = None, n_runs=1
) -> MultiRobotGridEnv:
    """Builds the environment named by ``env_cfg.name`` from its config dataclass.

    ``num_envs`` counts all environments: ``n_runs`` runs of ``num_envs / n_runs`` each.
    """
    if env_cfg.name not in ENVS:
        raise ValueError(f"unknown env {env_cfg.name!r}; choose one of {sorted(ENVS)}")
    return ENVS[env_cfg.name](
        env_cfg, n_robots=n_robots, num_envs=num_envs, device=device, seed=seed, n_runs=n_runs
    )
