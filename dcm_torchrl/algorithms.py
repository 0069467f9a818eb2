"""The algorithm registry: each algorithm's config, builder and linearisation, under its name.

The algorithms differ only in the formula of their TD error (the loss module and its
correlation matrix); the table, the batched update and action selection are shared.
``ALGORITHMS[name]`` is an :class:`Algorithm`: its config dataclass (the Hydra schema
``<name>_schema``), ``build(cfg, env, seed) -> Learner`` (``seed`` is one int, or one per
independent run of ``env``, whose learner then holds ``[R, n, S, A]`` tables), and its
:class:`Theory`, how the convergence analysis (:mod:`dcm_torchrl.analysis`, docs/theory.md)
linearises it.

``reference`` is no learner but the env's hand-coded policy (the chaser of the moving target, the
BFS policy of box pushing), expressed as a fixed Q table ``env.reference_values()``, so that it
runs through the same loop and logs the same curves.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from dcm_torchrl.checks import check
from dcm_torchrl.config import (
    DCMConfig,
    HystereticConfig,
    IQLConfig,
    MLPQConfig,
    ReferenceConfig,
    RegistryView,
    TableQConfig,
    TabularQConfig,
    VDNConfig,
    check_encoding,
)
from dcm_torchrl.envs import MultiRobotGridEnv
from dcm_torchrl.learners import Learner, NeuralLearner, NoUpdate, TabularLearner
from dcm_torchrl.modules import (
    BoltzmannPolicy,
    EpsilonGreedyPolicy,
    OneHotMLP,
    QTable,
    RobotMLP,
    RunStack,
    Schedule,
)
from dcm_torchrl.objectives import (
    DCMLoss,
    MultiRobotTDLoss,
    TabularQUpdate,
    VDNLoss,
    make_correlation,
    vdn_entry_rate,
)
from dcm_torchrl.objectives.correlation import MATRICES, identity, neighbors
from dcm_torchrl.objectives.linearised import update_matrix, vdn_update


# ---------------------------------------------------------------------------- builders
def _seeds(seed: int | list[int]) -> list[int]:
    return [int(seed)] if isinstance(seed, int) else [int(s) for s in seed]


def _table(env: MultiRobotGridEnv, init: float = 0.0, dtype: torch.dtype | None = None) -> QTable:
    """One shared ``[n, S, A]`` table, or ``[R, n, S, A]`` for a multi-run env."""
    runs = env.n_runs if env.n_runs > 1 else None
    table = QTable(env.n_robots, env.n_states, env.n_actions, init=init, n_runs=runs, dtype=dtype)
    return table.to(env.device)


def exploration_schedule(cfg: TabularQConfig) -> Schedule:
    """The exploration value of a config along training: the temperature (annealed
    geometrically) or epsilon (linearly), constant without a final value."""
    if cfg.exploration == "boltzmann":
        return Schedule(cfg.temperature, cfg.temperature_final, cfg.anneal_steps, "geometric")
    return Schedule(cfg.epsilon, cfg.epsilon_final, cfg.anneal_steps, "linear")


def make_policy(
    cfg: TabularQConfig, seed: int | list[int], device
) -> BoltzmannPolicy | EpsilonGreedyPolicy:
    """The exploration policy of a config: Boltzmann or epsilon-greedy, constant or annealed."""
    seeds = _seeds(seed)
    schedule = exploration_schedule(cfg)
    policy = BoltzmannPolicy if cfg.exploration == "boltzmann" else EpsilonGreedyPolicy
    return policy(schedule.start, schedule=schedule, seeds=seeds, device=device)


def step_size_schedule(cfg: TabularQConfig, alpha: float) -> Schedule | None:
    """The decay of an entry's step size ``alpha`` (the config's, or VDN's ``alpha / n``) to
    ``alpha_final`` (scaled alike), or None for a constant one."""
    if cfg.alpha_final is None or cfg.alpha_anneal_steps <= 0:
        return None
    final = cfg.alpha_final * alpha / cfg.alpha  # the same decay for VDN's alpha / n
    return Schedule(alpha, final, cfg.alpha_anneal_steps, "geometric", cfg.alpha_anneal_start)


def make_learner(
    cfg: TabularQConfig,
    env: MultiRobotGridEnv,
    seed,
    loss_class: type[MultiRobotTDLoss],
    *loss_args,
    alpha: float | None = None,
    dtype: torch.dtype | None = None,
    q=None,
) -> Learner:
    """The shared mechanism: a Q function (``q``: tables, or a network), a TD formula
    (``loss_class`` built with ``loss_args``), how it learns (the exact step, or Adam on the
    loss), a policy. An algorithm of your own calls it with its loss (docs/extending.md)."""
    policy = make_policy(cfg, seed, env.device)
    options = {"gamma": cfg.gamma, "waiting": cfg.waiting, "waiting_reward": cfg.waiting_reward}
    q = TableQConfig() if q is None else q
    check_encoding(env.encoding, q)  # a table reads the index; networks say what they read
    build_network = q_function(q.name).build  # None: the tables
    if build_network is not None:
        seeds = _seeds(seed)
        # Each run's network is initialised from its own seed: the same weights alone or in a
        # batch of runs.
        networks = [_seeded(lambda: build_network(q, env), s, env.device) for s in seeds]
        network = _checked_network(networks[0], q, env)  # -> [*B, n, A]
        network = network if len(seeds) == 1 else RunStack(networks)
        loss = loss_class(network, *loss_args, **options, delay_value=True, double_q=q.double_q)
        return NeuralLearner(
            network,
            loss,
            policy,
            seeds=seeds,
            lr=q.lr,
            batch_size=q.batch_size,
            buffer_size=q.buffer_size,
            learning_starts=q.learning_starts,
            updates_per_step=q.updates_per_step,
            tau=q.tau,
            hard_update_interval=q.hard_update_interval,
            device=env.device,
        )
    q_table = _table(env, init=cfg.init_q, dtype=dtype)
    loss = loss_class(q_table, *loss_args, **options)
    alpha = cfg.alpha if alpha is None else alpha
    schedule = step_size_schedule(cfg, alpha)
    update = TabularQUpdate(
        loss, alpha=alpha, beta=cfg.beta, duplicates=env.envs_per_run > 1, schedule=schedule
    )
    return TabularLearner(q_table, loss, update, policy)


# ---------------------------------------------------------------------------- Q functions
#: ``q.activation`` -> module class.
ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}


@dataclass(frozen=True)
class QFunction:
    """A ``q=<name>`` choice: its config dataclass (the Hydra schema ``q/<name>_schema``) and
    ``build(q_config, env) -> nn.Module`` mapping local states ``[*B, n]`` to ``[*B, n, A]``
    (None: the tables and their exact step)."""

    config: type
    build: Callable[[Any, MultiRobotGridEnv], nn.Module] | None


def _seeded(build: Callable[[], nn.Module], seed: int, device) -> nn.Module:
    """``build()`` with torch's generators seeded by ``seed`` (and left as they were)."""
    devices = [device] if torch.device(device).type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        return build()


def _checked_network(network: nn.Module, q, env: MultiRobotGridEnv) -> nn.Module:
    """``network``, once a probe observation shows it maps ``[*B, n, ...]`` to ``[*B, n, A]``."""
    probe = env.full_observation_spec["agents", "observation"].zero()[:2]  # [<=2, n, ...]
    with torch.no_grad():
        out = network(probe)
    expected = (probe.shape[0], env.n_robots, env.n_actions)  # one row for num_envs=1
    check(
        isinstance(out, torch.Tensor) and tuple(out.shape) == expected,
        f"q={q.name}: the network maps observations {tuple(probe.shape)} "
        f"(env.encoding={env.encoding}) to "
        f"{tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__}; "
        f"it must give [*B, n, A] = {list(expected)}",
    )
    return network


def _mlp(q: MLPQConfig, env: MultiRobotGridEnv) -> nn.Module:
    """Over the features (``env.encoding=features``) or the one-hot state index."""
    features = env.encoding == "features"
    return (RobotMLP if features else OneHotMLP)(
        env.n_robots,
        env.n_features if features else env.n_states,
        env.n_actions,
        depth=q.depth,
        num_cells=q.num_cells,
        activation=ACTIVATIONS[q.activation],
        share_params=q.share_params,
        device=env.device,
    )


#: Registry: ``q=<name>`` -> :class:`QFunction`; add yours with
#: :func:`dcm_torchrl.compose.register_q_function`.
Q_FUNCTIONS: dict[str, QFunction] = {
    "table": QFunction(TableQConfig, None),
    "mlp": QFunction(MLPQConfig, _mlp),
}


def q_function(name: str) -> QFunction:
    if name not in Q_FUNCTIONS:
        raise ValueError(f"unknown q={name!r}; choose one of {sorted(Q_FUNCTIONS)}")
    return Q_FUNCTIONS[name]


def build_dcm(cfg: DCMConfig, env: MultiRobotGridEnv, seed, dtype=None, q=None) -> Learner:
    f = make_correlation(
        cfg.correlation, env.n_robots, self_weight=cfg.self_weight, radius=cfg.radius, dtype=dtype
    )
    return make_learner(cfg, env, seed, DCMLoss, f.to(env.device), dtype=dtype, q=q)


def build_iql(cfg: IQLConfig, env: MultiRobotGridEnv, seed, dtype=None, q=None) -> Learner:
    """Independent Q-learning is DCM with ``f = I`` (and hysteretic learners IQL with ``beta``)."""
    f = make_correlation("identity", env.n_robots, dtype=dtype)
    return make_learner(cfg, env, seed, DCMLoss, f.to(env.device), dtype=dtype, q=q)


def build_vdn(cfg: VDNConfig, env: MultiRobotGridEnv, seed, dtype=None, q=None) -> Learner:
    alpha = entry_rate(cfg, env.n_robots)
    return make_learner(cfg, env, seed, VDNLoss, alpha=alpha, dtype=dtype, q=q)


def entry_rate(cfg: TabularQConfig, n: int) -> float:
    """The step size of one robot's table entry: ``alpha``, or VDN's (:func:`vdn_entry_rate`)."""
    if isinstance(cfg, VDNConfig):
        return vdn_entry_rate(cfg.alpha, n, cfg.step)
    return cfg.alpha


def reference_table(env: MultiRobotGridEnv) -> QTable:
    """The env's hand-coded policy as fixed tables, each run with its own layout (built once)."""
    if not hasattr(env, "reference_values"):
        raise ValueError(f"algo=reference: {type(env).__name__} has no hand-coded reference policy")
    q_table = _table(env)
    runs = q_table.run_tables()  # [R, n, S, A]
    for r in range(env.n_runs):  # off the hot path: each run's own layout
        runs.data[r].copy_(env.reference_values(run=r).expand_as(runs[r]))
    return q_table


def build_reference(cfg: ReferenceConfig, env: MultiRobotGridEnv, seed, dtype=None, q=None):
    env.reset()  # the reference may depend on the episode layout (the box's cell)
    # A tiny temperature: greedy, with uniform tie-breaking between equally good moves.
    policy = BoltzmannPolicy(1e-3, seeds=_seeds(seed), device=env.device)
    return TabularLearner(reference_table(env), loss=None, update=NoUpdate(), policy=policy)


# ---------------------------------------------------------------------------- linearisations
# How the theory tool sees each update (docs/theory.md): once V = Q, one joint transition moves
# the n taken entries by dQ = A Q + B R, one linear system per step size ("piece"): alpha, and
# with hysteresis beta for negative TD errors. f is built in float64, the analysis's precision.
F64 = torch.float64


def _rate_pieces(cfg: TabularQConfig) -> list[tuple[str, str, float]]:
    """``(piece, rate name, rate)``: one rate, or alpha for TD >= 0 and beta for TD < 0."""
    if cfg.beta is None:
        return [("", "alpha", cfg.alpha)]
    return [("TD >= 0", "alpha", cfg.alpha), ("TD < 0", "beta", cfg.beta)]


def _q_pieces(cfg: TabularQConfig, n: int, f: torch.Tensor, gamma: float) -> list:
    return [(p, name, rate, update_matrix(f, rate, gamma)) for p, name, rate in _rate_pieces(cfg)]


def _vdn_pieces(cfg: VDNConfig, n: int, f: None, gamma: float) -> list:
    return [
        (p, name, rate, vdn_update(n, rate, gamma, cfg.step)) for p, name, rate in _rate_pieces(cfg)
    ]


def _dcm_correlation(cfg: DCMConfig, n: int, position: torch.Tensor | None = None):
    """``f [n, n]`` (``[S, n, n]`` for a dynamic ``f`` and positions ``[S, n, 2]``), float64."""
    if cfg.correlation == "neighbors":
        if position is None:
            raise ValueError("correlation=neighbors is dynamic: pass the robots' positions [n, 2]")
        return neighbors(torch.as_tensor(position), cfg.radius, dtype=F64)
    return MATRICES[cfg.correlation](n, cfg.self_weight, F64)


def _beta_suffix(cfg: TabularQConfig) -> str:
    return "" if cfg.beta is None else f"+beta={cfg.beta:g}"


def _dcm_label(cfg: DCMConfig) -> str:
    detail = {"self": f"self w={cfg.self_weight:g}", "neighbors": f"neighbors r={cfg.radius:g}"}
    return f"dcm[{detail.get(cfg.correlation, cfg.correlation)}]{_beta_suffix(cfg)}"


@dataclass(frozen=True)
class Theory:
    """How the convergence analysis linearises one algorithm.

    Attributes:
        pieces: ``(cfg, n, f, gamma) -> [(piece, rate name, rate, LinearUpdate)]``.
        correlation: ``(cfg, n, position) -> f`` in float64, or None for an update without
            one (VDN's team sum).
        label: a short name for a config, e.g. ``dcm[uniform]``, ``vdn[per_robot]``.
        custom_matrix: the analysis may replace ``f`` by a user's matrix (DCM).
        dynamic: ``cfg -> bool``, whether ``f`` depends on the robots' positions.
        team: only the team sum ``sum_i Q_i`` is learnt (VDN): the other ``n - 1`` directions
            are marginal, so convergence is judged on the sum.
    """

    pieces: Callable[[Any, int, torch.Tensor | None, float], list]
    correlation: Callable[..., torch.Tensor] | None
    label: Callable[[Any], str]
    custom_matrix: bool = False
    dynamic: Callable[[Any], bool] = lambda cfg: False
    team: bool = False


@dataclass(frozen=True)
class Algorithm:
    """Everything the package knows about one algorithm."""

    config: type
    build: Callable[..., Learner]
    theory: Theory | None  # None: no learning update to analyse


def _independent(label: Callable[[Any], str]) -> Theory:
    """IQL and hysteretic learners: ``f = I``, one piece per rate."""
    return Theory(
        pieces=_q_pieces, correlation=lambda cfg, n, position=None: identity(n, F64), label=label
    )


ALGORITHMS: dict[str, Algorithm] = {
    "dcm": Algorithm(
        DCMConfig,
        build_dcm,
        Theory(
            pieces=_q_pieces,
            correlation=_dcm_correlation,
            label=_dcm_label,
            custom_matrix=True,
            dynamic=lambda cfg: cfg.correlation == "neighbors",
        ),
    ),
    "iql": Algorithm(IQLConfig, build_iql, _independent(lambda cfg: f"iql{_beta_suffix(cfg)}")),
    "hysteretic": Algorithm(
        HystereticConfig, build_iql, _independent(lambda cfg: f"hysteretic[beta={cfg.beta:g}]")
    ),
    "vdn": Algorithm(
        VDNConfig,
        build_vdn,
        Theory(
            pieces=_vdn_pieces,
            correlation=None,
            label=lambda cfg: f"vdn[{cfg.step}]{_beta_suffix(cfg)}",
            team=True,
        ),
    ),
    "reference": Algorithm(ReferenceConfig, build_reference, None),
}

#: config name -> config dataclass, read off the registry.
ALGO_CONFIGS: Mapping[str, type] = RegistryView(ALGORITHMS, "config")


def algorithm(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]


def build_learner(
    cfg, env: MultiRobotGridEnv, seed: int | list[int], dtype: torch.dtype | None = None, q=None
) -> Learner:
    """The learner of an algorithm config on ``env``; ``q``: a Q-function config (default:
    tables; ``MLPQConfig``: a network, :class:`~dcm_torchrl.learners.NeuralLearner`).

    ``dtype`` is the tables' (default: torch's); the correlation matrix stays float32, as the
    loss applies it to the table's dtype (the theory tool reads back the ``f`` actually used).
    """
    return algorithm(cfg.name).build(cfg, env, seed, dtype=dtype, q=q)
