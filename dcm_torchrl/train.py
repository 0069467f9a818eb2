"""Hydra entry point: ``python train.py env=moving_target robots=8`` (or ``dcm-train ...``)."""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from dcm_torchrl.compose import CONFIG_DIR, register_configs  # CONFIG_DIR: re-exported here

__all__ = ["CONFIG_DIR", "main", "run"]

# A side effect at import, on purpose: @hydra.main composes the config before it calls `main`,
# so the schemas (`defaults: [<name>_schema]` in conf/) must be in Hydra's ConfigStore before
# then, and nothing of ours runs earlier. It is safe: storing the same nodes again only replaces
# them (register_configs is idempotent), and it touches nothing but the ConfigStore. Scripts
# that compose conf/ themselves (scripts/analyze.py) rely on this import registering them too.
register_configs()


def run(cfg: DictConfig) -> dict:
    """Validates the composed config, trains, and returns the run summary."""
    from dcm_torchrl.config import validated
    from dcm_torchrl.trainer import Trainer

    config = validated(cfg)  # dataclasses: __post_init__ validates every value, no unknown key
    hydra_cfg = HydraConfig.get()
    run_dir = Path(hydra_cfg.runtime.output_dir)
    return Trainer(config).train(
        run_dir,
        variant=hydra_cfg.job.override_dirname,
        env_label=hydra_cfg.runtime.choices.get("env"),
    )


@hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> float:
    from dcm_torchrl.signals import RunStopped

    try:
        summary = run(cfg)
    except RunStopped as stop:  # a signal, or on_divergence=stop: the run's files are written
        print(stop.report(cfg.total_steps), file=sys.stderr)
        sys.exit(stop.exit_code)
    # Returned so that Hydra sweepers (e.g. Optuna) can optimise the final success rate.
    return summary["final"][summary["success_metric"]]


if __name__ == "__main__":
    main()
