"""Hydra entry point: ``python train.py env=moving_target robots=8`` (or ``dcm-train ...``)."""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from dcm_torchrl.config import register_configs

#: The repository's ``conf/`` directory (the package is used from a checkout: ``pip install -e .``).
CONFIG_DIR = str(Path(__file__).resolve().parents[1] / "conf")

register_configs()


def run(cfg: DictConfig) -> dict:
    """Validates the composed config, trains, and returns the run summary."""
    from dcm_torchrl.trainer import Trainer

    config = OmegaConf.to_object(cfg)  # dataclasses: __post_init__ validates every value
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    return Trainer(config).train(
        run_dir,
        variant=hydra_cfg.job.override_dirname,
        env_label=hydra_cfg.runtime.choices.get("env"),
    )


@hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> float:
    summary = run(cfg)
    # Returned so that Hydra sweepers (e.g. Optuna) can optimise the final success rate.
    return summary["final"][summary["success_metric"]]


if __name__ == "__main__":
    main()
