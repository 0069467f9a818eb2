"""Typed configuration: the algorithms', the run's and the theory tool's dataclasses.

Each YAML file in ``conf/`` starts from one of these schemas (``defaults: [<name>_schema,
_self_]``; :func:`dcm_torchrl.compose.register_configs` stores them, the env configs that sit
next to their environments and the algorithm registry's), so a misspelt key or a wrongly typed
value fails when Hydra composes the config, and ``__post_init__`` rejects out-of-range values,
naming the field and what is allowed, before any training starts. The dataclasses are the one
place that says what is allowed: the losses, updates and analysis take their values as given.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from omegaconf import MISSING, DictConfig, OmegaConf

from dcm_torchrl.checks import check as _check
from dcm_torchrl.checks import check_at_least as _check_at_least
from dcm_torchrl.checks import check_choice as _check_choice
from dcm_torchrl.envs import ENVS, BoxPushingConfig, MovingTargetConfig
from dcm_torchrl.errors import ConfigError
from dcm_torchrl.objectives.common import WAITING_MODES
from dcm_torchrl.objectives.correlation import CORRELATIONS
from dcm_torchrl.objectives.vdn import VDN_STEPS
from dcm_torchrl.rng import run_seeds

__all__ = [
    "ENV_CONFIGS",
    "RegistryView",
    "AnalyzeConfig",
    "BoxPushingConfig",
    "DCMConfig",
    "HystereticConfig",
    "IQLConfig",
    "MLPQConfig",
    "NeuralQConfig",
    "TableQConfig",
    "MovingTargetConfig",
    "ReferenceConfig",
    "TabularQConfig",
    "TrainConfig",
    "VDNConfig",
]


# ---------------------------------------------------------------------------- algorithms
@dataclass
class TabularQConfig:
    """What every tabular multi-Q learner shares: step size, discount, exploration, waiting robots."""

    name: str = MISSING
    alpha: float = 0.9  # learning rate, in (0, 1]
    gamma: float = 0.9  # discount factor, in [0, 1)
    exploration: str = "boltzmann"  # boltzmann (paper eq. 15) | epsilon_greedy
    temperature: float = 1.0  # Boltzmann temperature T (paper: 1), > 0; the start if annealed
    temperature_final: float | None = None  # anneal T geometrically to this (None: constant)
    epsilon: float = 0.1  # epsilon_greedy: exploration rate; the start if annealed
    epsilon_final: float | None = None  # anneal epsilon linearly to this (None: constant)
    anneal_steps: int = 0  # steps (per environment) over which T or epsilon is annealed
    waiting: str = "frozen"  # how waiting robots take part: frozen | excluded | learn
    waiting_reward: float = -1.0  # a waiting robot's reward under waiting=learn
    init_q: float = 0.0  # initial value of every table entry
    beta: float | None = None  # hysteresis: the rate of negative TD errors (None: alpha)
    # step-size decay: alpha (and beta) shrink geometrically to alpha_final over
    # alpha_anneal_steps, starting at step alpha_anneal_start (None: a constant alpha)
    alpha_final: float | None = None
    alpha_anneal_steps: int = 0
    alpha_anneal_start: int = 0

    def __post_init__(self):
        for key in ("alpha", "alpha_final"):
            value = getattr(self, key)
            _check(
                value is None or 0.0 < value <= 1.0,
                f"algo.{key}={value} is not allowed; it must be in (0, 1]",
            )
        _check_at_least("algo.alpha_anneal_steps", self.alpha_anneal_steps, 0)
        _check_at_least("algo.alpha_anneal_start", self.alpha_anneal_start, 0)
        _check(
            0.0 <= self.gamma < 1.0, f"algo.gamma={self.gamma} is not allowed; it must be in [0, 1)"
        )
        _check_choice("algo.exploration", self.exploration, ("boltzmann", "epsilon_greedy"))
        for key in ("temperature", "temperature_final"):
            value = getattr(self, key)
            _check(
                value is None or value > 0.0, f"algo.{key}={value} is not allowed; it must be > 0"
            )
        for key in ("epsilon", "epsilon_final"):
            value = getattr(self, key)
            _check(
                value is None or 0.0 <= value <= 1.0,
                f"algo.{key}={value} is not allowed; it must be in [0, 1]",
            )
        _check_at_least("algo.anneal_steps", self.anneal_steps, 0)
        _check_choice("algo.waiting", self.waiting, WAITING_MODES)
        _check(
            self.beta is None or 0.0 < self.beta <= 1.0,
            f"algo.beta={self.beta} is not allowed; it must be in (0, 1]",
        )


@dataclass
class DCMConfig(TabularQConfig):
    """DCM-MultiQ: y_i = R_i + gamma * sum_j f(i,j) V_j(s'_j) (paper eq. 2)."""

    name: str = "dcm"
    correlation: str = "uniform"  # f: uniform (paper, 1/n) | identity | self | neighbors
    self_weight: float = 0.5  # own weight w for correlation=self
    radius: float = 2.0  # correlation=neighbors: average over robots within this distance

    def __post_init__(self):
        super().__post_init__()
        _check_at_least("algo.radius", self.radius, 0)
        _check_choice("algo.correlation", self.correlation, CORRELATIONS)
        _check(
            0.0 <= self.self_weight <= 1.0,
            f"algo.self_weight={self.self_weight} is not allowed; it must be in [0, 1]",
        )


@dataclass
class IQLConfig(TabularQConfig):
    """Independent Q-learning: each robot on its own reward and its own next value (f = I)."""

    name: str = "iql"


@dataclass
class HystereticConfig(IQLConfig):
    """Hysteretic independent learners (Matignon et al. 2007): IQL with a smaller rate ``beta``
    for negative TD errors, so that a robot is slow to unlearn after a teammate's bad luck.

    It is IQL with ``beta`` set (the same builder); it keeps a name of its own because it is the
    paper's reference [11] and comparisons list it apart.
    """

    name: str = "hysteretic"
    beta: float | None = 0.1

    def __post_init__(self):
        super().__post_init__()
        _check(
            self.beta is not None, "algo=hysteretic needs algo.beta (without it, it is algo=iql)"
        )


@dataclass
class VDNConfig(TabularQConfig):
    """Value decomposition: Q_tot = sum_i Q_i, one team TD error shared by every robot."""

    name: str = "vdn"
    # joint: each entry moves alpha/n * delta, so Q_tot moves alpha * delta (stable);
    # per_robot: each entry moves alpha * delta, Q_tot n * alpha * delta (the gradient's step).
    step: str = "joint"

    def __post_init__(self):
        super().__post_init__()
        _check_choice("algo.step", self.step, VDN_STEPS)


@dataclass
class ReferenceConfig:
    """The env's hand-coded policy: the chaser (moving target) or BFS (box pushing)."""

    name: str = "reference"


# ---------------------------------------------------------------------------- the Q function
@dataclass
class TableQConfig:
    """Per-robot Q tables updated by the exact tabular step (the paper's learner)."""

    #: The observation encodings (``env.encoding``) it takes; the first is its default.
    ENCODINGS: ClassVar[tuple[str, ...]] = ("index",)

    name: str = "table"


#: Hidden-layer activations a network config can name.
ACTIVATIONS = ("relu", "tanh", "elu")


@dataclass
class NeuralQConfig:
    """What every network Q function shares: how it learns (Adam on the algorithm's TD
    objective, a replay buffer, target parameters). A network of your own extends it with its
    shape (docs/neural.md, "Adding a network")."""

    #: The observation encodings (``env.encoding``) the network takes; the first is its default.
    ENCODINGS: ClassVar[tuple[str, ...]] = ("features",)

    name: str = MISSING
    lr: float = 1e-3  # Adam's learning rate, > 0
    batch_size: int = 256  # transitions per gradient step
    buffer_size: int = 100_000  # replay buffer capacity (transitions), >= batch_size
    learning_starts: int = 1_000  # transitions stored before the first gradient step
    updates_per_step: int = 1  # gradient steps per joint step of the envs
    tau: float = 0.01  # soft update of the target parameters, in (0, 1]
    hard_update_interval: int = 0  # > 0: instead, copy them every this many gradient steps
    double_q: bool = False  # the target evaluates the online network's greedy next action

    def __post_init__(self):
        _check_at_least("q.learning_starts", self.learning_starts, 0)
        _check_at_least("q.hard_update_interval", self.hard_update_interval, 0)
        for key in ("batch_size", "updates_per_step"):
            value = getattr(self, key)
            _check_at_least(f"q.{key}", value, 1)
        _check(self.lr > 0, f"q.lr={self.lr} is not allowed; it must be > 0")
        _check(0.0 < self.tau <= 1.0, f"q.tau={self.tau} is not allowed; it must be in (0, 1]")
        _check(
            self.buffer_size >= self.batch_size,
            f"q.buffer_size={self.buffer_size} is not allowed; it must be >= "
            f"q.batch_size={self.batch_size}",
        )


@dataclass
class MLPQConfig(NeuralQConfig):
    """A Q network per robot (TorchRL MultiAgentMLP) over the env's features, or over the
    one-hot state index with ``env.encoding=index``, trained with Adam on the algorithm's TD
    objective, bootstrapping on target parameters (docs/neural.md)."""

    ENCODINGS: ClassVar[tuple[str, ...]] = ("features", "index")

    name: str = "mlp"
    depth: int = 2  # hidden layers
    num_cells: int = 64  # units per hidden layer
    activation: str = "relu"  # relu | tanh | elu
    share_params: bool = True  # one network for all robots, or one each

    def __post_init__(self):
        super().__post_init__()
        _check_at_least("q.depth", self.depth, 0)
        _check_at_least("q.num_cells", self.num_cells, 1)
        _check_choice("q.activation", self.activation, ACTIVATIONS)


# ---------------------------------------------------------------------------- the run
@dataclass
class TrainConfig:
    """A training run: `python train.py env=<env> algo=<algo> robots=<n> ...`."""

    env: Any = MISSING
    algo: Any = MISSING
    q: Any = MISSING  # the Q function: table (conf/q/table.yaml, the default) | mlp
    robots: int = 8  # number of robots n (the paper uses 2, 4, 8)
    seed: int = 0  # seeds the environments and action selection (run r of `runs`: seed + r)
    num_envs: int = 16  # environments in lockstep feeding one shared set of Q tables (per run)
    runs: int = 1  # independent runs in one process, seeds seed, seed+1, ...; each its own tables
    log_runs: str = "separate"  # runs > 1: separate (one run dir per seed) | aggregate (mean/std)
    total_steps: int = 20_000  # joint steps per environment
    device: str = "cpu"  # torch device: cpu, cuda, cuda:1, ...
    compile: bool = False  # fuse the training step with torch.compile (see docs/performance.md)
    # the hand-written C++ / OpenMP step where it applies (moving target, DCM / IQL, Boltzmann,
    # CPU), equal to the torch step bit for bit; elsewhere a warning and the torch step
    native: bool = False
    log_interval: int = 500  # steps per environment between TensorBoard points
    eval_interval: int = 2000  # steps between greedy evaluations (0: none)
    eval_steps: int = 1000  # joint steps of one greedy evaluation
    eval_envs: int = 16  # environments of the evaluation env
    eval_sample: bool = True  # also evaluate the exploration policy (frozen), under eval/sample/
    eval_render: bool = False  # also log a greedy episode as an image strip (eval/episode; Pillow)
    progress: bool = True  # show a progress bar
    exists: str = "overwrite"  # an existing run directory: overwrite | error
    # stop: end the run (files written, exit status 3) once every run's Q is not finite | continue
    on_divergence: str = "stop"
    # steps between checkpoints (0: only at the end and on a signal); see docs/reliability.md
    checkpoint_interval: int = 10_000
    checkpoint_keep: int = 2  # how many of the latest checkpoints a run directory keeps
    resume: str | None = None  # a run directory: continue its run from its latest checkpoint
    # A sweep as one batched run: grid.algo.alpha=[0.1,0.5] ... trains every point x runs seeds
    # in one batch, each (point, seed) in its own run directory (dcm_torchrl.grid, GRID_KEYS).
    grid: dict[str, Any] = dataclasses.field(default_factory=dict)
    # A record, written by the composition (dcm_torchrl.compose.record_presets; a value given is
    # replaced) and read by nothing: the files of the env's task family that conf/config.yaml
    # applied, e.g. [env_defaults/box_pushing, preset/box_pushing_dcm]; [] when none did.
    presets_applied: list[str] = dataclasses.field(default_factory=list)

    @property
    def run_seeds(self) -> list[int]:
        """The seed of each independent run: ``seed, seed + 1, ...``."""
        return run_seeds(self.seed, self.runs)

    @property
    def points(self) -> list[dict[str, Any]]:
        """The grid points (``{"algo.alpha": 0.1, ...}`` each), ``[{}]`` without a grid."""
        from dcm_torchrl.grid import flat_grid, grid_points

        return grid_points(flat_grid(self.grid))

    @property
    def total_runs(self) -> int:
        """The independent runs of the batch: ``runs`` seeds for each grid point."""
        return self.runs * len(self.points)

    def __post_init__(self):
        for key in ("robots", "num_envs", "runs", "total_steps", "log_interval"):
            _check_at_least(key, getattr(self, key), 1)
        _check_at_least("seed", self.seed, 0)
        _check_at_least("checkpoint_interval", self.checkpoint_interval, 0)
        _check_at_least("checkpoint_keep", self.checkpoint_keep, 1)
        _check_device(self.device)
        _check_choice("log_runs", self.log_runs, ("separate", "aggregate"))
        _check_choice("exists", self.exists, ("overwrite", "error"))
        _check_choice("on_divergence", self.on_divergence, ("stop", "continue"))
        for key in ("eval_interval", "eval_steps", "eval_envs"):
            value = getattr(self, key)
            minimum = 0 if key == "eval_interval" else 1
            _check_at_least(key, value, minimum)
        _check(
            not self.eval_render or self.eval_interval > 0,
            "eval_render=true is not allowed with eval_interval=0: it draws an episode of "
            "every evaluation, and there are none",
        )
        if self.q == MISSING:  # built in Python rather than composed: the tables
            self.q = TableQConfig()
        if self.env is not MISSING:
            if self.env.encoding is None:  # what the Q function takes
                self.env = dataclasses.replace(self.env, encoding=type(self.q).ENCODINGS[0])
            check_encoding(self.env.encoding, self.q)
        if self.grid:
            self._check_grid()
        if isinstance(self.q, NeuralQConfig):  # what a network learner does not do (yet)
            _check(
                not self.compile,
                f"compile=true fuses the tabular step; q={self.q.name} trains eagerly",
            )
            _check(
                self.algo.name != "reference",
                f"algo=reference is a fixed policy; it takes no q={self.q.name}",
            )
            beta = getattr(self.algo, "beta", None)
            _check(
                beta is None,
                f"algo.beta={beta} (hysteresis) is a tabular step size; "
                f"q={self.q.name} learns with q.lr",
            )

    def _check_grid(self) -> None:
        """A grid's keys may vary, its points are valid configs, and the run can hold them."""
        from dcm_torchrl.grid import check_grid, grid_points, point_algo

        flat = check_grid(self.grid, self.algo)
        for point in grid_points(flat):
            point_algo(self.algo, point)  # each point validated by the algorithm's dataclass
        _check(
            self.log_runs == "separate",
            "log_runs=aggregate is not allowed with grid.*: each grid point and seed logs as "
            "its own run (compare.py aggregates them)",
        )
        _check(
            isinstance(self.q, TableQConfig),
            f"grid.* varies the tabular step's numbers; q={self.q.name} learns with Adam",
        )


@dataclass
class AnalyzeConfig:
    """`python scripts/analyze.py robots=<n> algo=<algo> ...` (conf/analyze.yaml, docs/theory.md)."""

    algo: Any = MISSING
    robots: int = 8
    samples: int = 1000  # random layouts for a dynamic correlation
    grid_size: int = 10  # the layouts' grid side
    seed: int = 0  # seeds the layouts and the random row-stochastic matrices
    matrix: Any = None  # rows of a custom f (checked by analysis.linear.as_correlation)
    sweep: bool = False  # every algorithm and correlation: the figures of docs/theory.md
    empirical_steps: int = 500  # steps of the real update on a self-loop (0: skip the check)
    out: str | None = None  # output directory

    def __post_init__(self):
        for key, low in (("robots", 1), ("samples", 1), ("grid_size", 1), ("empirical_steps", 0)):
            value = getattr(self, key)
            _check_at_least(key, value, low)


def check_encoding(encoding: str, q) -> None:
    """``q`` (a Q-function config) takes observations written as ``encoding``."""
    encodings = type(q).ENCODINGS
    _check(
        encoding in encodings,
        f"env.encoding={encoding} is not allowed with q={q.name}: it takes "
        f"{' or '.join(encodings)}",
    )


def _check_device(device: str) -> None:
    """``device`` names a torch device that this machine has."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise ValueError(
            f"device={device!r} is not a torch device; use cpu, cuda, cuda:<index>, mps, ..."
        ) from None
    if parsed.type == "cuda":
        _check(
            torch.cuda.is_available(),
            f"device={device} is not available here: torch.cuda.is_available() is False",
        )
        _check(
            parsed.index is None or parsed.index < torch.cuda.device_count(),
            f"device={device} is not available here: {torch.cuda.device_count()} CUDA device(s)",
        )


def _config_problems(node: DictConfig, obj, prefix: str = "") -> list[str]:
    """What the dataclasses cannot see for themselves: keys no schema declares (added with
    Hydra's ``+key=value``, which a typo's error message suggests) and non-finite numbers."""
    problems = []
    names = {f.name for f in dataclasses.fields(obj)}
    for key in node:
        name = f"{prefix}{key}"
        if key not in names:
            problems.append(
                f"{name} is not a key of {type(obj).__name__}; the keys are {sorted(names)}"
            )
            continue
        value = getattr(obj, key)
        if dataclasses.is_dataclass(value) and isinstance(node[key], DictConfig):
            problems += _config_problems(node[key], value, f"{name}.")
        elif isinstance(value, float) and not math.isfinite(value):
            problems.append(f"{name}={value} is not allowed; it must be a finite number")
    return problems


def validated(cfg: DictConfig):
    """The dataclasses of a composed config (their ``__post_init__`` checks every value), once
    no key is unknown and no number is non-finite; :class:`~dcm_torchrl.errors.ConfigError`
    (a ``ValueError``) naming each problem."""
    try:
        config = OmegaConf.to_object(cfg)
    except ValueError as error:  # a dataclass's __post_init__: the message names the value
        raise ConfigError(str(error)) from None
    problems = _config_problems(cfg, config)
    if problems:
        raise ConfigError("; ".join(problems))
    return config


class RegistryView(Mapping):
    """``name -> getattr(entry, attribute)`` over a registry dict, read-only and always in step
    with it: a name registered later (``dcm_torchrl.compose.register_env``) is in it at once,
    with no second dict to keep up to date."""

    def __init__(self, registry: Mapping[str, Any], attribute: str):
        self._registry, self._attribute = registry, attribute

    def __getitem__(self, name: str):
        return getattr(self._registry[name], self._attribute)

    def __iter__(self):
        return iter(self._registry)

    def __len__(self) -> int:
        return len(self._registry)


#: Registry: env config name -> schema (each environment class names its own config).
ENV_CONFIGS: Mapping[str, type] = RegistryView(ENVS, "Config")
