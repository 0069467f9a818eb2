"""Compose ``conf/`` exactly as ``python train.py <overrides>`` does, for scripts and tests.

    from dcm_torchrl.compose import compose_config

    composed = compose_config(["env=box_pushing", "algo=iql", "seed=3"])
    composed.config    # the validated TrainConfig (dataclasses, every __post_init__ run)
    composed.run_dir   # runs/box_pushing/robots_2/iql/seed_3: train.py's hydra.run.dir
    composed.variant   # Hydra's override_dirname ("" here: env, algo, seed are excluded)

The run directory, the env label and the variant are read from Hydra's own config
(``hydra.run.dir``, ``hydra.runtime.choices``, ``hydra.job.override_dirname`` of
``conf/config.yaml``), so they follow that file: the layout is written down once, there.
"""

from __future__ import annotations

import copy
import importlib.resources
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.core.object_type import ObjectType
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

from dcm_torchrl.algorithms import ALGORITHMS, Q_FUNCTIONS, QFunction
from dcm_torchrl.config import (
    ENV_CONFIGS,
    AnalyzeConfig,
    NeuralQConfig,
    TrainConfig,
    validated,
)
from dcm_torchrl.errors import ConfigError


def config_dir(package: Path) -> Path:
    """The configs of the package in directory ``package``: ``<package>/conf`` where they were
    installed with it (a wheel: ``pip install .``), else the repository's top-level ``conf/``
    next to it (a checkout, ``pip install -e .``): pyproject.toml ships that one as the other."""
    installed = package / "conf"
    return installed if installed.is_dir() else package.parent / "conf"


#: Where ``config.yaml`` is: the installed ``dcm_torchrl/conf``, or the checkout's ``conf/``.
CONFIG_DIR = str(config_dir(Path(__file__).resolve().parent))


def run_leaf(seed: int, runs: int, log_runs: str) -> str:
    """The last level of a run directory: ``seed_<k>``, or ``aggregate_seeds_<k>-<k+R-1>`` for
    ``runs=R log_runs=aggregate``, so that an aggregate never replaces a seed's own run."""
    if int(runs) > 1 and log_runs == "aggregate":
        return f"aggregate_seeds_{seed}-{int(seed) + int(runs) - 1}"
    return f"seed_{seed}"


def resume_or(resume: str | None, run_dir: str) -> str:
    """The run directory: the one being resumed (``resume=<dir>``, or the directory of the
    checkpoint file given), else ``run_dir``."""
    if resume is None:
        return run_dir
    path = Path(resume)
    if path.is_file():
        path = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    return str(path)


#: What conf/env/ and conf/algo/ have YAML files for; a name registered later is stored as
#: a config of its own (``env=<name>``, ``algo=<name>``) as well as a schema.
SHIPPED_ENVS = frozenset(ENV_CONFIGS)
SHIPPED_ALGORITHMS = frozenset(ALGORITHMS)


def register_configs() -> None:
    """Stores every schema in Hydra's ConfigStore (idempotent: storing a name again replaces it).

    ``conf/*.yaml`` start from them (``defaults: [<name>_schema, _self_]``): the run
    (``train_schema``), the theory tool (``analyze_schema``), each env's config, each entry
    of the algorithm registry and each Q function (``q=table|mlp``). It also registers the
    ``dcm_run_leaf`` and ``dcm_resume_or`` resolvers that ``conf/config.yaml``'s run
    directories use.
    """
    OmegaConf.register_new_resolver("dcm_run_leaf", run_leaf, replace=True)
    OmegaConf.register_new_resolver("dcm_resume_or", resume_or, replace=True)
    cs = ConfigStore.instance()
    train = OmegaConf.structured(TrainConfig)
    OmegaConf.set_struct(train.grid, False)  # grid.<any key>=[...]: checked by dcm_torchrl.grid
    cs.store(name="train_schema", node=train)
    cs.store(name="analyze_schema", node=AnalyzeConfig)
    for name, node in ENV_CONFIGS.items():
        cs.store(group="env", name=f"{name}_schema", node=node)
        if name not in SHIPPED_ENVS:  # a registered env: env=<name> without a YAML file
            cs.store(group="env", name=name, node=node)
    for name, algorithm in ALGORITHMS.items():
        cs.store(group="algo", name=f"{name}_schema", node=algorithm.config)
        if name not in SHIPPED_ALGORITHMS:
            cs.store(group="algo", name=name, node=algorithm.config)
    for name, q in Q_FUNCTIONS.items():
        cs.store(group="q", name=f"{name}_schema", node=q.config)


def register_q_function(name: str, config: type, build) -> None:
    """Makes ``q=<name>`` a network learner: ``config`` extends ``NeuralQConfig`` (how it
    learns) with the network's options, ``build(q_config, env)`` returns the network
    ``[*B, n] -> [*B, n, A]``. Its schema ``q/<name>_schema`` is stored at once (docs/neural.md)."""
    if not issubclass(config, NeuralQConfig):
        raise TypeError(f"q={name}: {config.__name__} must extend NeuralQConfig")
    Q_FUNCTIONS[name] = QFunction(config, build)
    register_configs()


def register_algorithm(name: str, config: type, build, theory=None) -> None:
    """Makes ``algo=<name>`` an algorithm: ``config`` a dataclass extending ``TabularQConfig``
    with ``name = "<name>"`` (its values are the defaults; no YAML file is needed),
    ``build(cfg, env, seed, dtype=None, q=None) -> Learner`` (usually
    :func:`~dcm_torchrl.algorithms.make_learner` with a TD loss of your own), and optionally
    the :class:`~dcm_torchrl.algorithms.Theory` the theory tool linearises it by
    (docs/extending.md)."""
    from dcm_torchrl.algorithms import Algorithm
    from dcm_torchrl.config import TabularQConfig

    if not issubclass(config, TabularQConfig):
        raise TypeError(f"algo={name}: {config.__name__} must extend TabularQConfig")
    if config.name != name:
        raise ValueError(f"algo={name}: {config.__name__}.name is {config.name!r}, not {name!r}")
    ALGORITHMS[name] = Algorithm(config, build, theory)  # ALGO_CONFIGS is a view of it
    register_configs()


def register_env(env_class: type) -> None:
    """Makes ``env=<name>`` a task: ``env_class`` extends
    :class:`~dcm_torchrl.envs.MultiRobotGridEnv`, and its ``Config`` dataclass (extending
    ``GridTaskConfig``) names it (``name = "<name>"``; its values are the defaults, no YAML
    file is needed). The env then trains, evaluates and renders like the shipped ones; it
    has no task family (``task=none``: no presets) unless a YAML says otherwise
    (docs/extending.md)."""
    from dcm_torchrl.envs import ENVS, MultiRobotGridEnv
    from dcm_torchrl.envs.base import GridTaskConfig

    if not (isinstance(env_class, type) and issubclass(env_class, MultiRobotGridEnv)):
        raise TypeError(f"{env_class!r} must be a class extending MultiRobotGridEnv")
    config = getattr(env_class, "Config", None)
    if not (isinstance(config, type) and issubclass(config, GridTaskConfig)):
        raise TypeError(f"{env_class.__name__}.Config must be a dataclass extending GridTaskConfig")
    ENVS[config.name] = env_class  # ENV_CONFIGS is a view of it
    register_configs()


#: The groups of conf/config.yaml's defaults list that the env's task family selects:
#: ``env_defaults/<task>`` and ``preset/<task>_<algo>`` (or the preset given, e.g. ``paper``).
PRESET_GROUPS = ("env_defaults", "preset")


def config_exists(sources, path: str) -> bool:
    """Whether config ``path`` (``<group>/<name>``) is in one of ``sources``, the search path
    a composition used (``hydra.runtime.config_sources``: conf/, ``--config-dir``,
    ``hydra.searchpath``, Hydra's own package, the ConfigStore)."""
    for source in sources:
        if source.schema == "file" and Path(source.path, f"{path}.yaml").is_file():
            return True
        if source.schema == "pkg":
            package = source.path.replace("/", ".")
            try:
                if importlib.resources.files(package).joinpath(f"{path}.yaml").is_file():
                    return True
            except ModuleNotFoundError:
                pass
        stored = ConfigStore.instance().get_type(f"{path}.yaml")
        if source.schema == "structured" and stored == ObjectType.CONFIG:
            return True
    return False


def applied_presets(hydra_cfg: DictConfig) -> list[str]:
    """The ``env_defaults`` and ``preset`` files that a composition applied, in the defaults
    list's order, e.g. ``["env_defaults/box_pushing", "preset/box_pushing_dcm"]``: each group's
    choice (``hydra.runtime.choices``) where that file exists (the entries are optional)."""
    choices, sources = hydra_cfg.runtime.choices, hydra_cfg.runtime.config_sources
    paths = [f"{group}/{choices[group]}" for group in PRESET_GROUPS if choices.get(group)]
    return [path for path in paths if config_exists(sources, path)]


def record_presets(cfg: DictConfig, hydra_cfg: DictConfig) -> None:
    """Sets ``cfg.presets_applied`` (:func:`applied_presets`) in a composed run config; ``train.py``
    and :func:`compose_config` both call it before validating, so the two agree.

    Refuses (:class:`~dcm_torchrl.errors.ConfigError`) an env config of a task that has a family
    (``conf/task/<env.name>.yaml``) but names none, e.g. a map of your own whose defaults list
    starts from ``box_pushing_schema``: it would silently get neither the task's run settings
    nor its tuned presets. ``task=<family>`` (or ``task=none``) on the command line decides.
    """
    if "presets_applied" not in cfg:  # another root config (scripts/analyze.py's)
        return
    choices = hydra_cfg.runtime.choices
    env_name = OmegaConf.select(cfg, "env.name", default=None)
    chosen = {o.lstrip("+~").split("=", 1)[0] for o in hydra_cfg.overrides.task}
    if (
        choices.get("task") == "none"
        and "task" not in chosen
        and env_name is not None
        and config_exists(hydra_cfg.runtime.config_sources, f"task/{env_name}")
    ):
        raise ConfigError(
            f"env={choices.get('env')} is a map of the {env_name} task but names no task "
            f"family, so it would get neither env_defaults/{env_name} nor "
            f"preset/{env_name}_<algo>: start its defaults list from {env_name} (defaults: "
            f"[{env_name}, _self_]) or add '- override /task@_global_.task: {env_name}' after "
            f"_self_ (task={env_name} on the command line does the same; task=none runs it "
            "without them)"
        )
    with read_write(cfg), open_dict(cfg):
        cfg.presets_applied = applied_presets(hydra_cfg)


@dataclass(frozen=True)
class ComposedConfig:
    """One composition of ``conf/``, with what Hydra would tell the job about itself."""

    cfg: DictConfig  # what @hydra.main hands the task function (no ``hydra`` node)
    config: Any  # ``cfg`` validated into the dataclasses; None when composed with validate=False
    run_dir: Path  # ``hydra.run.dir`` resolved, relative to the working directory as in train.py
    env_label: str | None  # the env config chosen (``hydra.runtime.choices.env``), e.g. box_pushing
    variant: str  # ``hydra.job.override_dirname``: the overrides that set this run apart


def compose_config(
    overrides: Sequence[str] = (), *, config_name: str = "config", validate: bool = True
) -> ComposedConfig:
    """Composes ``conf/<config_name>.yaml`` with ``overrides`` as ``python train.py`` would.

    Registers the schemas first (idempotent). With ``validate`` (the default) the config is
    converted into the dataclasses, whose ``__post_init__`` raises ``ValueError`` for a bad
    value, as ``train.run`` does before training. ``config_name="analyze"`` composes the root
    config of ``scripts/analyze.py``.
    Hydra overrides (``hydra.run.dir=...``, ``hydra.job.config.override_dirname...``) apply.
    """
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        full = compose(config_name, overrides=list(overrides), return_hydra_config=True)
    record_presets(full, full.hydra)  # as train.py does, before validating
    # `${hydra:...}` in hydra.run.dir resolves against the HydraConfig singleton: set it to this
    # composition for the lookup, as Hydra's run_job does, then put back whatever was there.
    previous = HydraConfig.instance().cfg
    try:
        HydraConfig.instance().set_config(full)
        hydra_cfg = HydraConfig.get()
        run_dir = Path(str(hydra_cfg.run.dir))
        env_label = hydra_cfg.runtime.choices.get("env")
        variant = str(hydra_cfg.job.override_dirname)
    finally:
        HydraConfig.instance().cfg = previous
    cfg = copy.deepcopy(full)
    with read_write(cfg), open_dict(cfg):
        del cfg["hydra"]
    config = validated(cfg) if validate else None
    return ComposedConfig(cfg, config, run_dir, env_label, variant)
