"""Hydra entry point: ``python train.py env=moving_target robots=8`` (or ``dcm-train ...``)."""

from __future__ import annotations

import copy
import shlex
import sys
import time
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf, open_dict

from dcm_torchrl.compose import CONFIG_DIR, register_configs  # CONFIG_DIR: re-exported here

__all__ = [
    "CONFIG_DIR",
    "config_choices",
    "hydra_record",
    "main",
    "report_end",
    "resumed_trainer",
    "run",
]

# A side effect at import, on purpose: @hydra.main composes the config before it calls `main`,
# so the schemas (`defaults: [<name>_schema]` in conf/) must be in Hydra's ConfigStore before
# then, and nothing of ours runs earlier. It is safe: storing the same nodes again only replaces
# them (register_configs is idempotent), and it touches nothing but the ConfigStore. Scripts
# that compose conf/ themselves (scripts/analyze.py) rely on this import registering them too.
register_configs()


def config_choices(group: str) -> str:
    """The options of a config group, for ``--help`` (``${dcm_choices:env}`` in
    conf/hydra/help/train.yaml): those Hydra finds (conf/, the search path, the ConfigStore),
    without the ``<name>_schema`` entries that the group's files start from."""
    from hydra.core.global_hydra import GlobalHydra

    hydra_global = GlobalHydra.instance()
    if hydra_global.is_initialized():
        options = hydra_global.config_loader().get_group_options(group)
    else:  # outside a Hydra application: conf/ alone
        options = [p.stem for p in (Path(CONFIG_DIR) / group).glob("*.yaml")]
    return ", ".join(sorted(o for o in options if not o.endswith("_schema")))


def shown(value) -> str:
    """A value as the command line writes it (``true``, ``null``), for ``--help``."""
    return {True: "true", False: "false", None: "null"}.get(value, str(value))


OmegaConf.register_new_resolver("dcm_choices", config_choices, replace=True)
OmegaConf.register_new_resolver("dcm_shown", shown, replace=True)


def run(cfg: DictConfig) -> dict:
    """Validates the composed config, trains (or resumes), and returns the run summary.

    However the training ends (completed, stopped by a signal, diverged, an error) once it has
    written its files, the end-of-run lines (:func:`report_end`) are printed first."""
    from dcm_torchrl.compose import record_presets
    from dcm_torchrl.config import validated
    from dcm_torchrl.trainer import Trainer

    record_presets(cfg, HydraConfig.get())  # presets_applied, as compose_config sets it
    config = validated(cfg)  # dataclasses: __post_init__ validates every value, no unknown key
    hydra_cfg = HydraConfig.get()
    if config.resume is not None:
        trainer, arguments = resumed_trainer(config, list(hydra_cfg.overrides.task)), {}
    else:
        trainer = Trainer(config)
        arguments = {
            "run_dir": Path(hydra_cfg.runtime.output_dir),
            "variant": hydra_cfg.job.override_dirname,
            "env_label": hydra_cfg.runtime.choices.get("env"),
            "record": hydra_record(cfg, hydra_cfg),
        }
        if config.grid:  # each point logs as the job of its own command line would
            arguments.update(grid_arguments(cfg, hydra_cfg, config.points), record=None)
    try:
        return trainer.train(**arguments)
    finally:
        report_end(trainer)
        if config.grid:  # Hydra made the batch's own directory; the points are elsewhere
            _remove_if_empty(Path(hydra_cfg.runtime.output_dir))


def grid_arguments(cfg: DictConfig, hydra_cfg, points: list[dict]) -> dict:
    """A grid's ``point_variants`` and ``point_records``: for each point, Hydra's override
    dirname and ``.hydra/`` files of the job ``python train.py <its command line>`` (the
    overrides without ``grid.``, with the point's values)."""
    from dcm_torchrl.grid import override_dirname, point_overrides

    overrides = list(hydra_cfg.overrides.task)
    naming = hydra_cfg.job.config.override_dirname
    variants, records = [], []
    for point in points:
        line = point_overrides(overrides, point)
        variant = override_dirname(line, list(naming.exclude_keys), naming.item_sep, naming.kv_sep)
        point_cfg = copy.deepcopy(cfg)
        with open_dict(point_cfg):
            for key, value in point.items():
                OmegaConf.update(point_cfg, key, value)
            point_cfg.grid = {}
        point_hydra = OmegaConf.create(OmegaConf.to_container(hydra_cfg))
        point_hydra.overrides.task = line
        point_hydra.job.override_dirname = variant
        variants.append(variant)
        records.append(hydra_record(point_cfg, point_hydra, line))
    return {"point_variants": variants, "point_records": records}


def _remove_if_empty(path: Path) -> None:
    """Removes the directory Hydra made for a grid job (and its variant's, once empty), if
    nothing but Hydra's empty job log is in it: nothing of a run is ever removed."""
    log = path / f"{HydraConfig.get().job.name}.log"
    try:
        if log.is_file() and log.stat().st_size == 0:
            log.unlink()
        path.rmdir()  # fails unless empty
        path.parent.rmdir()
    except OSError:
        pass


def report_end(trainer) -> None:
    """Prints the end of the run (:meth:`Trainer.end_of_run`) on stdout and appends it to each
    run directory's ``train.log``; nothing if the trainer wrote no run (refused before it)."""
    from dcm_torchrl.report import LOG_FILE, append_block

    block = trainer.end_of_run()
    if block is None:
        return
    print(block, flush=True)
    heading = f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {shlex.join(['python', *sys.argv])}"
    for run_dir in trainer.dirs:
        try:
            append_block(run_dir, block, heading)
        except OSError as error:  # the run's own files are written; say so and go on
            print(f"could not write {Path(run_dir) / LOG_FILE}: {error}", file=sys.stderr)


def resumed_trainer(config, overrides: list[str]):
    """``resume=<dir>``: the trainer of ``<dir>``'s latest checkpoint, to continue in ``<dir>``.

    The run's config is the checkpoint's. The command line may change only what changes no
    number the run computes (``total_steps`` to train longer, ``progress``, ...); any other
    override is refused, naming it.
    """
    from dcm_torchrl.checkpoint import RESUMABLE_CHANGES, config_from_checkpoint, load
    from dcm_torchrl.trainer import Trainer

    payload = load(config.resume)
    changes = {}
    for override in overrides:
        key = override.lstrip("+~").split("=", 1)[0]
        changes[key] = getattr(config, key) if key in RESUMABLE_CHANGES else override
    trainer = Trainer(config_from_checkpoint(payload, changes))
    trainer.load_state_dict(payload)
    return trainer


def hydra_record(cfg: DictConfig, hydra_cfg, overrides: list[str] | None = None) -> dict[str, str]:
    """The ``.hydra/`` files Hydra itself would write (its ``output_subdir`` is null in
    conf/config.yaml): the composed config, Hydra's config and the overrides, unresolved."""
    line = list(hydra_cfg.overrides.task) if overrides is None else overrides
    overrides = OmegaConf.create(line)
    return {
        ".hydra/config.yaml": OmegaConf.to_yaml(cfg),
        ".hydra/hydra.yaml": OmegaConf.to_yaml(OmegaConf.create({"hydra": hydra_cfg})),
        ".hydra/overrides.yaml": OmegaConf.to_yaml(overrides),
    }


def _in_multirun() -> bool:
    """Whether this job is one of a ``-m`` sweep (Hydra's run mode)."""
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


@hydra.main(config_path=CONFIG_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> float:
    from dcm_torchrl.errors import Refused
    from dcm_torchrl.signals import Diverged, RunStopped

    try:
        summary = run(cfg)
    except Diverged as stop:  # on_divergence=stop: the run's files are written
        print(stop.report(), file=sys.stderr)
        if _in_multirun():  # one diverged job is a result of the sweep, not the sweep's end
            return float("nan")
        sys.exit(stop.exit_code)
    except RunStopped as stop:  # a signal (or writes that failed): the sweep stops too
        print(stop.report(), file=sys.stderr)
        sys.exit(stop.exit_code)
    except Refused as error:  # a bad value, a taken directory, resume=<dir> of no run, ...
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)
    # Returned so that Hydra sweepers (e.g. Optuna) can optimise the final success rate.
    return summary["final"][summary["success_metric"]]


if __name__ == "__main__":
    main()
