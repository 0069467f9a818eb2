"""Config composition, and errors that name the bad value before training starts."""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from dcm_torchrl.config import ALGO_CONFIGS, ENV_CONFIGS, DCMConfig, TrainConfig
from dcm_torchrl.train import CONFIG_DIR


def load(*overrides):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("config", overrides=list(overrides))
    return OmegaConf.to_object(cfg)


def test_defaults_compose():
    cfg = load()
    assert isinstance(cfg, TrainConfig)
    assert isinstance(cfg.algo, DCMConfig)
    assert cfg.env.name == "moving_target" and cfg.algo.name == "dcm"
    assert cfg.algo.alpha == 0.9 and cfg.algo.gamma == 0.9 and cfg.algo.temperature == 1.0


@pytest.mark.parametrize("env", sorted(ENV_CONFIGS))
@pytest.mark.parametrize("algo", sorted(ALGO_CONFIGS))
def test_every_registered_config_composes(env, algo):
    cfg = load(f"env={env}", f"algo={algo}", "robots=3")
    assert cfg.env.name == env and cfg.algo.name == algo and cfg.robots == 3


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
    paper = load("env=box_pushing", "preset=paper")
    assert paper.robots == 2
    assert (paper.algo.alpha, paper.algo.gamma, paper.algo.beta) == (0.9, 0.9, None)
    assert (paper.algo.exploration, paper.algo.temperature, paper.algo.anneal_steps) == (
        "boltzmann",
        1.0,
        0,
    )
    iql = load("env=box_pushing", "algo=iql")
    assert iql.algo.alpha == 0.1 and not hasattr(iql.algo, "beta")
    # The command line still wins over a preset.
    assert load("env=box_pushing", "algo.alpha=0.3", "robots=3").algo.alpha == 0.3
    # The moving target keeps the paper's settings.
    mt = load()
    assert (mt.algo.alpha, mt.algo.exploration, mt.robots) == (0.9, "boltzmann", 8)
