"""docs/extending.md, step by step: ``docs/examples/extensions.py`` adds an environment
(``env=rendezvous``), an algorithm (``algo=team_iql``) and a correlation matrix
(``algo.correlation=ring``) through the registries; each is checked here on its own (specs,
hand-computed numbers, its config and its errors) and trained through train.py. The
registrations are global, so the module takes them back afterwards."""

from __future__ import annotations

import json
import sys

import pytest
import torch
from helpers import ROOT, config

EXAMPLES = ROOT / "docs" / "examples"


@pytest.fixture(scope="module")
def ext():
    """The example module, imported (which registers its three parts), and unregistered after."""
    from hydra.core.config_store import ConfigStore

    from dcm_torchrl.algorithms import ALGORITHMS
    from dcm_torchrl.envs import ENVS
    from dcm_torchrl.objectives.correlation import CORRELATIONS, MATRICES

    sys.path.insert(0, str(EXAMPLES))
    try:
        import extensions
    finally:
        sys.path.remove(str(EXAMPLES))
    yield extensions
    # (ENV_CONFIGS and ALGO_CONFIGS are views of ENVS and ALGORITHMS)
    for registry, name in ((ENVS, "rendezvous"), (ALGORITHMS, "team_iql"), (MATRICES, "ring")):
        registry.pop(name, None)
    CORRELATIONS.remove("ring")
    repo = ConfigStore.instance().repo
    for group, name in (("env", "rendezvous"), ("algo", "team_iql")):
        for stored in (f"{name}.yaml", f"{name}_schema.yaml"):
            repo[group].pop(stored, None)
    sys.modules.pop("extensions", None)


# ------------------------------------------------------------------------- the environment
def test_the_new_env_keeps_torchrls_contract(ext):
    from torchrl.envs.utils import check_env_specs

    env = ext.RendezvousEnv(n_robots=3, num_envs=8, seed=0)
    check_env_specs(env)
    td = env.rollout(30, break_when_any_done=False)  # partial resets included
    assert td["next", "agents", "reward"].shape == (8, 30, 3, 1)
    assert td["agents", "observation"].max() < env.n_states == 81  # (2 * 5 - 1)^2


def place(env, position) -> None:
    """Puts the env's one environment into a hand-made state: robots at ``position [n, 2]``."""
    n = env.n_robots
    state = {
        "position": torch.tensor([position]),
        "waiting": torch.zeros(1, n, dtype=torch.bool),
        "step_count": torch.zeros(1, dtype=torch.int64),
    }
    env.set_env_state({"state": state, "rng": env.rng.get_state()})


def test_the_new_env_follows_its_rules_by_hand(ext):
    env = ext.RendezvousEnv(n_robots=3, num_envs=1, seed=0)
    env.reset()
    place(env, [[2, 2], [2, 3], [1, 2]])
    # Robot i sees robot i + 1 (mod 3): offsets (0, 1), (-1, -1), (1, 0), shifted by G - 1 = 4.
    assert env.state_index().tolist() == [[4 * 9 + 5, 3 * 9 + 3, 5 * 9 + 4]]
    # Robot 0 up -> (1, 2), robot 1 left -> (2, 2), robot 2 down -> (2, 2): no meeting.
    out = env.step_tensors(torch.tensor([[0, 2, 1]]))
    assert out.reward.tolist() == [[-1.0, -1.0, -1.0]] and not out.terminated.any()


def test_the_new_env_ends_the_episode_when_the_team_meets(ext):
    env = ext.RendezvousEnv(n_robots=3, num_envs=1, seed=0, meet_reward=50.0, bump_reward=-90.0)
    env.reset()
    place(env, [[0, 0], [0, 1], [1, 0]])
    # Robot 0 up (off the grid: bumps, stays at (0, 0)), robot 1 left, robot 2 up: all at (0, 0).
    out = env.step_tensors(torch.tensor([[0, 2, 0]]))
    assert out.reward.tolist() == [[-90.0 + 50.0, -1.0 + 50.0, -1.0 + 50.0]]
    assert out.terminated.tolist() == [True]


def test_the_new_env_is_configured_and_refused_like_the_shipped_ones(ext):
    cfg = config("env=rendezvous", "robots=3", "env.grid_size=4")
    assert type(cfg.env) is ext.RendezvousConfig and cfg.env.grid_size == 4
    with pytest.raises(ValueError, match=r"env.grid_size=1 is not allowed; it must be >= 2"):
        config("env=rendezvous", "env.grid_size=1")
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match=r"rendezvous"):
        config("env=no_such_env")  # Hydra's error lists the registered env among the choices


# --------------------------------------------------------------------------- the algorithm
def test_the_team_reward_td_error_by_hand(ext):
    loss = ext.TeamRewardLoss(torch.nn.Identity(), gamma=0.5)
    q_taken = torch.tensor([[1.0, 2.0]])  # Q_i(s_i, a_i)   [B=1, n=2]
    next_q = torch.tensor([[[0.0, 3.0], [4.0, 1.0]]])  # [1, 2, A=2]: V = (3, 4)
    reward = torch.tensor([[1.0, 3.0]])  # team mean 2
    waiting = torch.zeros(1, 2, dtype=torch.bool)
    delta, update = loss.td_error(q_taken, next_q, reward, torch.tensor([False]), waiting)
    assert delta.tolist() == [[2.0 + 0.5 * 3 - 1.0, 2.0 + 0.5 * 4 - 2.0]]  # [2.5, 2.0]
    assert update.all()
    delta, _ = loss.td_error(q_taken, next_q, reward, torch.tensor([True]), waiting)
    assert delta.tolist() == [[1.0, 0.0]]  # terminal: y_i = mean_j R_j


def test_the_new_algorithm_is_configured_and_refused(ext):
    from dcm_torchrl.algorithms import build_learner
    from dcm_torchrl.envs import make_env

    cfg = config("algo=team_iql", "robots=2", "algo.alpha=0.5")
    assert type(cfg.algo) is ext.TeamIQLConfig and cfg.algo.alpha == 0.5
    env = make_env(cfg.env, n_robots=2, num_envs=4, seed=0)
    learner = build_learner(cfg.algo, env, seed=0)
    assert isinstance(learner.loss, ext.TeamRewardLoss)
    with pytest.raises(ValueError, match=r"algo.alpha"):
        config("algo=team_iql", "algo.alpha=2")
    from dcm_torchrl.compose import register_algorithm

    with pytest.raises(ValueError, match=r"TeamIQLConfig.name is 'team_iql', not 'other'"):
        register_algorithm("other", ext.TeamIQLConfig, ext.build_team_iql)


# ------------------------------------------------------------------ the correlation matrix
def test_the_ring_matrix_by_hand(ext):
    assert ext.ring(4, 0.5).tolist() == [
        [0.5, 0.25, 0.0, 0.25],
        [0.25, 0.5, 0.25, 0.0],
        [0.0, 0.25, 0.5, 0.25],
        [0.25, 0.0, 0.25, 0.5],
    ]
    assert ext.ring(2, 0.5).tolist() == [[0.5, 0.5], [0.5, 0.5]]  # both neighbours are one robot
    assert ext.ring(1, 0.5).tolist() == [[1.0]]


def test_dcm_learns_with_the_ring_and_the_theory_tool_reads_it(ext):
    from dcm_torchrl import analysis as an
    from dcm_torchrl.algorithms import build_learner
    from dcm_torchrl.envs import make_env

    cfg = config("algo.correlation=ring", "algo.self_weight=0.4", "robots=5")
    env = make_env(cfg.env, n_robots=5, num_envs=2, seed=0)
    learner = build_learner(cfg.algo, env, seed=0)
    assert torch.allclose(learner.loss.correlation.matrix, ext.ring(5, 0.4))
    assert learner.loss.correlation.form is None  # not a I + b 11^T: the matrix product
    f = an.correlation_of(cfg.algo, 5)
    assert f.dtype == torch.float64 and torch.allclose(f, ext.ring(5, 0.4, torch.float64))
    with pytest.raises(ValueError, match=r"ring"):  # the choices listed include it
        config("algo.correlation=no_such_matrix")


def test_a_matrix_that_is_not_row_stochastic_is_refused(ext):
    from dcm_torchrl.objectives import make_correlation, register_correlation
    from dcm_torchrl.objectives.correlation import CORRELATIONS, MATRICES

    register_correlation("broken", lambda n, w, dtype=None: torch.ones(n, n, dtype=dtype))
    try:
        with pytest.raises(ValueError, match=r"each row of a correlation matrix must sum to 1"):
            make_correlation("broken", 3)
        with pytest.raises(ValueError, match=r"built in and dynamic"):
            register_correlation("neighbors", ext.ring)
    finally:
        MATRICES.pop("broken")
        CORRELATIONS.remove("broken")


# ------------------------------------------------------------------ all three, trained
@pytest.mark.parametrize(
    "overrides",
    [["env=rendezvous", "robots=3"], ["algo.correlation=ring", "robots=4"],
     ["env=rendezvous", "algo=team_iql", "robots=3"]],
    ids=["env", "correlation", "algorithm"],
)  # fmt: skip
def test_each_extension_trains_through_train_py(ext, overrides, tmp_path, train_py):
    run_dir = tmp_path / "run"
    train_py(*overrides, "total_steps=300", "num_envs=4", "eval_interval=300", "eval_steps=100",
             "eval_envs=2", "progress=false", f"hydra.run.dir={run_dir}")  # fmt: skip
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["completed"] and summary["steps"] == 300
    metric = "meetings_per_1000_steps" if "env=rendezvous" in overrides else None
    assert metric is None or summary["success_metric"] == metric
    assert f"eval/{summary['success_metric']}" in summary["final"]
    assert torch.load(run_dir / "qtable.pt")["table"].abs().sum() > 0
