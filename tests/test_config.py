"""Config composition, and errors that name the bad value before training starts."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from helpers import config as helpers_config
from helpers import load_script, registered
from hydra.core.config_store import ConfigStore
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from dcm_torchrl.compose import CONFIG_DIR, compose_config
from dcm_torchrl.config import DCMConfig, TrainConfig

CONF = Path(CONFIG_DIR)
ENVS = sorted(p.stem for p in (CONF / "env").glob("*.yaml"))
ALGOS = sorted(p.stem for p in (CONF / "algo").glob("*.yaml"))


def load(*overrides):
    return compose_config(overrides).config


def test_defaults_compose():
    cfg = load()
    assert isinstance(cfg, TrainConfig)
    assert isinstance(cfg.algo, DCMConfig)
    assert cfg.env.name == "moving_target" and cfg.algo.name == "dcm"
    assert cfg.algo.alpha == 0.9 and cfg.algo.gamma == 0.9 and cfg.algo.temperature == 1.0


def test_every_registered_schema_has_a_config_file():
    assert ENVS and ALGOS
    assert set(registered("env")) <= set(ENVS) and set(registered("algo")) == set(ALGOS)


def _group_file(group: str, name: str) -> tuple[str, list]:
    """The schema that ``conf/<group>/<name>.yaml`` starts from, and its YAML layers (the files
    it extends first; ``defaults`` lists a schema, a parent file of the group, ``_self_``)."""
    node = OmegaConf.load(CONF / group / f"{name}.yaml")
    schema, layers = None, []
    for entry in node.pop("defaults"):
        if not isinstance(entry, str):  # a defaults-list override: the env's task family
            continue
        if entry == "_self_":
            layers.append(node)
        elif entry.endswith("_schema"):
            schema = entry
        else:
            schema, parent = _group_file(group, entry)
            layers += parent
    return schema, layers


def _task_family(env: str) -> str:
    """The task family ``conf/env/<env>.yaml`` names (``override /task@_global_.task: <task>``),
    or the env file it extends names; ``none`` (conf/config.yaml's default) if none does."""
    parent = None
    for entry in OmegaConf.load(CONF / "env" / f"{env}.yaml").defaults:
        if not isinstance(entry, str):
            ((key, task),) = entry.items()
            if key.startswith("override /task"):
                return task
        elif entry != "_self_" and not entry.endswith("_schema"):
            parent = entry
    return _task_family(parent) if parent else "none"


def _expected(env: str, algo: str, *overrides: str) -> TrainConfig:
    """The documented layering of conf/config.yaml, merged by hand: the schemas, the root file,
    env and algo files, ``env_defaults/<task>``, ``preset/<task>_<algo>`` (the env's task
    family, recorded in ``presets_applied``), then the command line."""
    cs = ConfigStore.instance()
    root = OmegaConf.load(CONF / "config.yaml")
    del root["defaults"], root["hydra"]
    groups = {}
    for group, name in (("env", env), ("algo", algo), ("q", "table")):
        schema, layers = _group_file(group, name)
        groups[group] = OmegaConf.merge(cs.load(f"{group}/{schema}.yaml").node, *layers)
    task = _task_family(env)
    optional = [CONF / "env_defaults" / f"{task}.yaml", CONF / "preset" / f"{task}_{algo}.yaml"]
    applied = [p for p in optional if p.exists()]
    merged = OmegaConf.merge(
        cs.load("train_schema.yaml").node,
        root,
        groups,
        *[OmegaConf.load(p) for p in applied],
        {"presets_applied": [f"{p.parent.name}/{p.stem}" for p in applied]},
        OmegaConf.from_dotlist(list(overrides)),
    )
    return OmegaConf.to_object(merged)


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("algo", ALGOS)
def test_every_config_composes_to_its_files(env, algo):
    composed = compose_config([f"env={env}", f"algo={algo}", "robots=3"])
    cfg = composed.config
    assert cfg == _expected(env, algo, "robots=3")
    assert cfg.algo.name == algo and cfg.robots == 3 and composed.env_label == env
    assert cfg.env.name in registered("env") and cfg.algo.name in registered("algo")


def test_overrides_win_and_set_the_variant():
    composed = compose_config(
        ["env=box_pushing", "algo=iql", "robots=3", "seed=4", "algo.alpha=0.3", "num_envs=5"]
    )
    cfg = composed.config
    assert cfg == _expected(
        "box_pushing", "iql", "robots=3", "seed=4", "algo.alpha=0.3", "num_envs=5"
    )
    assert (cfg.algo.alpha, cfg.robots, cfg.seed, cfg.num_envs) == (0.3, 3, 4, 5)
    assert cfg.algo.epsilon_final == 0.05  # the rest of the preset still applies
    # env, algo, robots and seed have directories of their own; the others name the variant.
    assert composed.variant == "algo.alpha=0.3,num_envs=5"
    assert composed.run_dir == Path(
        "runs/box_pushing/robots_3/iql/algo.alpha=0.3,num_envs=5/seed_4"
    )
    assert compose_config(["hydra.run.dir=elsewhere/run"]).run_dir == Path("elsewhere/run")
    # validate=False: the DictConfig as @hydra.main passes it, no dataclasses, no checks.
    raw = compose_config(["algo.alpha=2"], validate=False)
    assert raw.config is None and raw.cfg.algo.alpha == 2 and "hydra" not in raw.cfg


@pytest.mark.parametrize(
    "overrides",
    [
        ["robots=1", "num_envs=2", "total_steps=20", "log_interval=10", "eval_interval=0", "seed=3"],
        ["env=box_pushing_rooms", "algo=vdn", "algo.step=per_robot", "total_steps=20",
         "log_interval=10", "eval_interval=0", "algo.waiting=learn", "num_envs=1"],
    ],
)  # fmt: skip
def test_compose_config_knows_where_train_py_writes(tmp_path, train_py, overrides):
    composed = compose_config([*overrides, "progress=false"])
    train_py(*overrides, "progress=false", cwd=tmp_path)
    (summary_file,) = tmp_path.rglob("summary.json")
    assert summary_file == tmp_path / composed.run_dir / "summary.json"
    summary = json.loads(summary_file.read_text())
    assert summary["variant"] == composed.variant and summary["env"] == composed.env_label
    # the config as validated: what a null resolves to (env.encoding) is what ran
    assert summary["config"] == OmegaConf.to_container(OmegaConf.structured(composed.config))


def test_draw_map_script(tmp_path, capsys):
    out = tmp_path / "map.png"
    assert load_script("draw_map").main(["env=box_pushing_rooms", "seed=2", f"out={out}"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize(
    "override, message",
    [
        ("algo.alpha=0", "algo.alpha=0.0 is not allowed; it must be in (0, 1]"),
        ("algo.alpha=1.5", "algo.alpha=1.5"),
        ("algo.gamma=1.0", "algo.gamma=1.0 is not allowed; it must be in [0, 1)"),
        ("algo.gamma=-0.1", "algo.gamma=-0.1"),
        ("algo.temperature=0", "algo.temperature=0.0 is not allowed; it must be > 0"),
        ("algo.temperature=-1", "algo.temperature"),
        ("robots=0", "robots=0 is not allowed; it must be >= 1"),
        ("num_envs=0", "num_envs=0"),
        (
            "algo.waiting=sleep",
            "algo.waiting='sleep' is not allowed; choose one of ['excluded', 'frozen', 'learn']",
        ),
        ("algo.correlation=bogus", "algo.correlation='bogus'"),
        ("env.observation=polar", "env.observation='polar'"),
    ],
)
def test_bad_values_fail_with_a_message_naming_them(override, message):
    with pytest.raises(ValueError) as err:
        load(override)
    assert message in str(err.value)


def test_unknown_key_fails():
    with pytest.raises(ConfigCompositionException) as err:
        load("algo.alpah=0.5")
    assert "alpah" in str(err.value.__cause__ or err.value)


def test_wrong_type_fails():
    with pytest.raises((ConfigCompositionException, ValidationError)) as err:
        load("robots=many")
    assert "robots" in str(err.value.__cause__ or err.value)


def test_unknown_env_fails_listing_the_choices():
    with pytest.raises(ConfigCompositionException) as err:
        load("env=mars")
    assert "mars" in str(err.value) and "moving_target" in str(err.value)


def test_unknown_top_level_key_fails():
    with pytest.raises((ConfigCompositionException, ConfigKeyError)):
        load("robot=3")


@pytest.mark.parametrize(
    "override, message",
    [
        ("algo.exploration=softmax", "algo.exploration='softmax'"),
        ("algo.epsilon=1.5", "algo.epsilon=1.5 is not allowed; it must be in [0, 1]"),
        ("algo.temperature_final=0", "algo.temperature_final=0.0 is not allowed"),
        ("algo.anneal_steps=-1", "algo.anneal_steps=-1"),
        ("algo=vdn algo.step=half", "algo.step='half'"),
        ("algo=hysteretic algo.beta=0", "algo.beta=0.0 is not allowed; it must be in (0, 1]"),
        ("eval_steps=0", "eval_steps=0 is not allowed"),
        (
            "env=box_pushing env.layout=S..",
            "env.layout is not a valid map: layout must have exactly one 'E'",
        ),
    ],
)
def test_more_bad_values(override, message):
    with pytest.raises(ValueError) as err:
        load(*override.split())
    assert message in str(err.value)


def test_box_pushing_comes_with_its_tuned_preset_and_the_paper_preset_restores_the_paper():
    tuned = load("env=box_pushing")
    assert tuned.robots == 2 and tuned.total_steps == 30000
    assert (tuned.algo.alpha, tuned.algo.beta, tuned.algo.exploration) == (
        0.1,
        0.01,
        "epsilon_greedy",
    )
    assert (tuned.algo.correlation, tuned.algo.self_weight) == ("self", 0.75)
    paper = load("env=box_pushing", "preset=paper")
    assert paper.robots == 2
    assert (paper.algo.alpha, paper.algo.gamma, paper.algo.beta) == (0.9, 0.9, None)
    assert paper.algo.correlation == "uniform"
    assert (paper.algo.exploration, paper.algo.temperature, paper.algo.anneal_steps) == (
        "boltzmann",
        1.0,
        0,
    )
    iql = load("env=box_pushing", "algo=iql")
    # The DCM preset's beta does not reach IQL (no field, or none set: no hysteresis).
    assert iql.algo.alpha == 0.1 and getattr(iql.algo, "beta", None) is None
    # The command line still wins over a preset.
    assert load("env=box_pushing", "algo.alpha=0.3", "robots=3").algo.alpha == 0.3
    # The moving target keeps the paper's settings.
    mt = load()
    assert (mt.algo.alpha, mt.algo.exploration, mt.robots) == (0.9, "boltzmann", 8)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["+algo.alpah=0.01"], "algo.alpah is not a key of DCMConfig; the keys are ['alpha'"),
        (["q=mlp", "+q.cells=8"], "q.cells is not a key of MLPQConfig"),
        (["+envs=1"], "envs is not a key of TrainConfig"),
        (["algo.init_q=nan"], "algo.init_q=nan is not allowed; it must be a finite number"),
        (["env.step_reward=-inf"], "env.step_reward=-inf is not allowed; it must be a finite"),
        (["seed=-1"], "seed=-1 is not allowed; it must be >= 0"),
        (["device=foo"], "device='foo' is not a torch device"),
    ],
)
def test_what_the_schemas_alone_let_through_is_refused(overrides, message):
    """Issue 12, item 8: a key no schema declares (Hydra's `+key=` adds it), a non-finite
    number, a negative seed and an unknown device fail before training, naming the key."""
    with pytest.raises(ValueError, match=re.escape(message)):
        compose_config(overrides)


def test_cuda_is_refused_by_name_where_there_is_none():
    import torch

    if torch.cuda.is_available():  # a GPU machine: the same config composes
        assert compose_config(["device=cuda"]).config.device == "cuda"
    else:
        with pytest.raises(ValueError, match=r"device=cuda is not available here"):
            compose_config(["device=cuda"])


@pytest.mark.parametrize(
    "overrides",
    [["robots=8"], ["env=box_pushing", "algo=iql", "q=mlp"], ["env=box_pushing_rooms", "robots=3"],
     ["algo=vdn", "algo.beta=0.1", "preset=paper"], ["algo=reference"], ["runs=4"]],
)  # fmt: skip
def test_config_yaml_is_the_text_omegaconf_writes(overrides):
    """config.yaml is emitted by PyYAML directly (fast enough for 1024 runs in one process);
    its text is OmegaConf's, so it reads back into the same config."""
    from dataclasses import asdict

    from dcm_torchrl.rundir import config_yaml

    config = asdict(helpers_config(*overrides))
    assert config_yaml(config) == OmegaConf.to_yaml(OmegaConf.create(config))
    assert config_yaml({"a": (1, 2), "b": {"c": None}}) == "a:\n- 1\n- 2\nb:\n  c: null\n"
