"""Typed configuration: one dataclass per environment and algorithm, registered with Hydra.

Each YAML file in ``conf/env`` and ``conf/algo`` starts from the schema registered here
(``defaults: [<name>_schema, _self_]``), so a misspelt key or a wrongly typed value fails when
Hydra composes the config, and ``__post_init__`` rejects out-of-range values, naming the field
and what is allowed, before any training starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from dcm_torchrl.envs.box_pushing import DEFAULT_LAYOUT
from dcm_torchrl.envs.layout import box_candidates, parse_layout
from dcm_torchrl.objectives.correlation import CORRELATIONS
from dcm_torchrl.objectives.multiq import WAITING_MODES


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_beta(beta) -> None:
    _check(
        beta is None or 0.0 < beta <= 1.0, f"algo.beta={beta} is not allowed; it must be in (0, 1]"
    )


def _check_choice(name: str, value: str, allowed) -> None:
    _check(value in allowed, f"{name}={value!r} is not allowed; choose one of {sorted(allowed)}")


# ---------------------------------------------------------------------------- environments
@dataclass
class MovingTargetConfig:
    """Paper case study 2: catch a randomly moving target (see docs/environments.md)."""

    name: str = "moving_target"
    grid_size: int = 10  # side of the square grid
    max_steps: int = 500  # truncate an episode after this many steps
    observation: str = "relative"  # "relative": target offset (361 states); "absolute": both cells
    step_reward: float = -1.0  # reward of an ordinary move
    bump_reward: float = -90.0  # reward of a move off the grid (the robot stays)
    grab_reward: float = 180.0  # bonus for grabbing the target
    target_moves: bool = True  # False: the target never moves (a sanity-check variant)

    def __post_init__(self):
        _check(
            self.grid_size >= 2, f"env.grid_size={self.grid_size} is not allowed; it must be >= 2"
        )
        _check(
            self.max_steps >= 1, f"env.max_steps={self.max_steps} is not allowed; it must be >= 1"
        )
        _check_choice("env.observation", self.observation, ("relative", "absolute"))


@dataclass
class BoxPushingConfig:
    """Paper case study 1: find a box, then push it to the exit together (see docs/environments.md)."""

    name: str = "box_pushing"
    layout: str = DEFAULT_LAYOUT  # ASCII map: '#' wall, 'S' start, 'E' exit, '.' free
    max_steps: int = 500  # truncate an episode after this many steps
    step_reward: float = -1.0  # ordinary move, and a successful push
    bump_reward: float = -90.0  # search: a move into a wall or off the grid (the robot stays)
    find_reward: float = 180.0  # search: entering the box's cell
    disagree_reward: float = -90.0  # push: the robots chose different directions
    blocked_reward: float = -90.0  # push: all agreed, but a wall or the edge blocks the box
    exit_reward: float = 180.0  # push: the box reaches the exit (the task is finished)
    redraw_box: bool = False  # True: a new box cell every episode (else one per run)

    def __post_init__(self):
        _check(
            self.max_steps >= 1, f"env.max_steps={self.max_steps} is not allowed; it must be >= 1"
        )
        try:
            box_candidates(parse_layout(self.layout))
        except ValueError as err:
            raise ValueError(f"env.layout is not a valid map: {err}") from None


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

    def __post_init__(self):
        _check(
            0.0 < self.alpha <= 1.0, f"algo.alpha={self.alpha} is not allowed; it must be in (0, 1]"
        )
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
        _check(
            self.anneal_steps >= 0,
            f"algo.anneal_steps={self.anneal_steps} is not allowed; it must be >= 0",
        )
        _check_choice("algo.waiting", self.waiting, WAITING_MODES)


@dataclass
class DCMConfig(TabularQConfig):
    """DCM-MultiQ: y_i = R_i + gamma * sum_j f(i,j) V_j(s'_j) (paper eq. 2)."""

    name: str = "dcm"
    correlation: str = "uniform"  # f: uniform (paper, 1/n) | identity | self | neighbors
    self_weight: float = 0.5  # own weight w for correlation=self
    radius: float = 2.0  # correlation=neighbors: average over robots within this distance
    beta: float | None = None  # hysteresis: rate for negative TD errors (None: alpha)

    def __post_init__(self):
        super().__post_init__()
        _check_beta(self.beta)
        _check(self.radius >= 0, f"algo.radius={self.radius} is not allowed; it must be >= 0")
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
class HystereticConfig(TabularQConfig):
    """Hysteretic independent learners (Matignon et al. 2007): slow to unlearn after bad luck."""

    name: str = "hysteretic"
    beta: float = 0.1  # rate for negative TD errors (alpha for positive ones)

    def __post_init__(self):
        super().__post_init__()
        _check_beta(self.beta)


@dataclass
class VDNConfig(TabularQConfig):
    """Value decomposition: Q_tot = sum_i Q_i, one team TD error shared by every robot."""

    name: str = "vdn"
    # joint: each entry moves alpha/n * delta, so Q_tot moves alpha * delta (stable);
    # per_robot: each entry moves alpha * delta, Q_tot n * alpha * delta (the gradient's step).
    step: str = "joint"

    def __post_init__(self):
        super().__post_init__()
        _check_choice("algo.step", self.step, ("joint", "per_robot"))


@dataclass
class ReferenceConfig:
    """The env's hand-coded policy: the chaser (moving target) or BFS (box pushing)."""

    name: str = "reference"


# ---------------------------------------------------------------------------- the run
@dataclass
class TrainConfig:
    """A training run: `python train.py env=<env> algo=<algo> robots=<n> ...`."""

    env: Any = MISSING
    algo: Any = MISSING
    robots: int = 8  # number of robots n (the paper uses 2, 4, 8)
    seed: int = 0  # seeds the environments and action selection (run r of `runs`: seed + r)
    num_envs: int = 16  # environments in lockstep feeding one shared set of Q tables (per run)
    runs: int = 1  # independent runs in one process, seeds seed, seed+1, ...; each its own tables
    log_runs: str = "separate"  # runs > 1: separate (one run dir per seed) | aggregate (mean/std)
    total_steps: int = 20_000  # joint steps per environment
    device: str = "cpu"  # torch device: cpu, cuda, cuda:1, ...
    compile: bool = False  # fuse the training step with torch.compile (see docs/performance.md)
    log_interval: int = 500  # steps per environment between TensorBoard points
    eval_interval: int = 2000  # steps between greedy evaluations (0: none)
    eval_steps: int = 1000  # joint steps of one greedy evaluation
    eval_envs: int = 16  # environments of the evaluation env
    progress: bool = True  # show a progress bar
    exists: str = "overwrite"  # an existing run directory: overwrite | error

    @property
    def run_seeds(self) -> list[int]:
        """The seed of each independent run: ``seed, seed + 1, ...``."""
        return [self.seed + r for r in range(self.runs)]

    def __post_init__(self):
        _check(self.robots >= 1, f"robots={self.robots} is not allowed; it must be >= 1")
        _check(self.num_envs >= 1, f"num_envs={self.num_envs} is not allowed; it must be >= 1")
        _check(self.runs >= 1, f"runs={self.runs} is not allowed; it must be >= 1")
        _check_choice("log_runs", self.log_runs, ("separate", "aggregate"))
        _check(
            self.total_steps >= 1, f"total_steps={self.total_steps} is not allowed; it must be >= 1"
        )
        _check(
            self.log_interval >= 1,
            f"log_interval={self.log_interval} is not allowed; it must be >= 1",
        )
        _check_choice("exists", self.exists, ("overwrite", "error"))
        for key in ("eval_interval", "eval_steps", "eval_envs"):
            value = getattr(self, key)
            minimum = 0 if key == "eval_interval" else 1
            _check(value >= minimum, f"{key}={value} is not allowed; it must be >= {minimum}")


#: Registries: config name -> schema.
ENV_CONFIGS: dict[str, type] = {
    "moving_target": MovingTargetConfig,
    "box_pushing": BoxPushingConfig,
}
ALGO_CONFIGS: dict[str, type] = {
    "dcm": DCMConfig,
    "iql": IQLConfig,
    "hysteretic": HystereticConfig,
    "vdn": VDNConfig,
    "reference": ReferenceConfig,
}


def register_configs() -> None:
    """Stores every schema in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    for name, node in ENV_CONFIGS.items():
        cs.store(group="env", name=f"{name}_schema", node=node)
    for name, node in ALGO_CONFIGS.items():
        cs.store(group="algo", name=f"{name}_schema", node=node)
