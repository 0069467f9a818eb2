"""An up-front memory estimate of a training run: a config that cannot fit is refused before
anything is allocated, with a message that names the size of each part.

Why: the big parts of a run are sized by a few config values that multiply (the states per
robot ``S``, which grows as ``env.grid_size`` squared or to the fourth; ``num_envs``, ``runs``,
``robots``, ``q.buffer_size``). Without a check, ``env.grid_size=10000`` or
``num_envs=1000000000`` dies in an out-of-memory traceback, or is killed by the kernel without a
word, after minutes of allocating gigabytes (building the env alone allocates per environment).
The estimate reads the config only: ``S`` and the feature count come from the env class
(``count_states(config)``, the formula its constructor uses), so nothing is built and the check
costs microseconds.

:func:`estimate` gives the bytes of each part, :func:`check_fits` raises :class:`DoesNotFit`
(a ``ValueError``, refused like every other config check) when their sum exceeds 90% of the
memory available on ``cfg.device``. The sizes of tables, replay buffers and networks are computed
exactly from their shapes; the per-environment bytes are measured constants (see below), an
upper-ish bound rather than an exact count.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import torch

from dcm_torchrl.config import NeuralQConfig, TrainConfig
from dcm_torchrl.envs import ENVS
from dcm_torchrl.errors import ConfigError
from dcm_torchrl.objectives.correlation import MATRICES

__all__ = ["FRACTION", "DoesNotFit", "available_memory", "check_fits", "estimate", "format_bytes"]

#: Refuse a run whose estimate exceeds this share of the available memory (the rest: torch,
#: Python, the allocator's slack, what the estimate leaves out).
FRACTION = 0.9

# Environments: bytes per environment, plus per robot of an environment, covering the env's
# state and cached observation, its specs, the random keys, the trainer's metrics and the
# per-step temporaries (action values, sampling, the update, partial resets). Measured on CPU
# (torch 2.13) as the peak RSS of a Trainer after 12 training steps with env.max_steps=5 (so
# that every environment also resets) at num_envs=262144, minus the same at num_envs=2, per
# environment: moving target 442 B (1 robot), 1710 (8 robots), 5726 (32); box pushing 450 (1),
# 2254 (8); algo=vdn with epsilon-greedy 2326 (8); evaluation environments (eval_envs=262144,
# one evaluation) 486 (1), 2222 (8). 512 + 320 per robot is above every one of them.
ENV_BYTES = 512
ROBOT_BYTES = 320
# algo.correlation=neighbors builds [B, n, n] matrices from [B, n, n, 2] offsets every step:
# measured 1664 B (8 robots) and 23433 B (32 robots) more per environment, about 26 n^2.
NEIGHBOR_PAIR_BYTES = 32
# The hand-coded policy's table is built once per run for evaluation (env.reference_values):
# its temporaries measured 162 B (relative, grid 600) and 194 B (absolute, grid 30) per state.
REFERENCE_STATE_BYTES = 256
# A network learner: weights, target weights, gradients and Adam's two moments.
NETWORK_COPIES = 5

INDEX_BYTES = 8  # int64: state indices, actions, positions


class DoesNotFit(ConfigError):
    """The config's estimated memory exceeds what the device has (:func:`check_fits`); a
    ``ValueError``, and a :class:`~dcm_torchrl.errors.Refused` that train.py prints as one line."""


@dataclass(frozen=True)
class Part:
    """One part of a run's memory: its bytes, what sizes it, and what would make it smaller."""

    name: str
    bytes: int
    detail: str
    reduce: str


def estimate(cfg: TrainConfig) -> dict[str, int]:
    """Bytes of each part of the run ``cfg`` trains (``"Q tables"``, ``"environments"``, ...),
    computed from the config alone; only the parts the run has."""
    return {part.name: part.bytes for part in _parts(cfg)}


def check_fits(cfg: TrainConfig, available: int | None = None) -> None:
    """Raises :class:`DoesNotFit` (a ``ValueError``) naming each part's size when the run
    ``cfg`` needs more than :data:`FRACTION` of ``available`` bytes (default: the memory
    available on ``cfg.device``, see :func:`available_memory`; unknown: no check)."""
    try:
        parts = sorted(_parts(cfg), key=lambda part: -part.bytes)
    except NotImplementedError:  # an env of one's own that cannot count its states: no check
        return
    total = sum(part.bytes for part in parts)
    if available is None:
        available = available_memory(cfg.device)
        if available is None:
            return
    if total <= FRACTION * available:
        return
    sizes = ", ".join(f"{p.name} {format_bytes(p.bytes)} ({p.detail})" for p in parts)
    raise DoesNotFit(
        f"this run does not fit in memory: it needs about {format_bytes(total)}, more than "
        f"{FRACTION:.0%} of the {format_bytes(available)} available on {cfg.device}: {sizes}; "
        f"reduce {parts[0].reduce}"
    )


def available_memory(device: str | torch.device) -> int | None:
    """Bytes free for a run on ``device``, or None where they cannot be read.

    CUDA: the device's free memory (``torch.cuda.mem_get_info``). CPU: ``MemAvailable`` of
    ``/proc/meminfo`` (else the physical memory), capped by a cgroup (container) limit.
    """
    device = torch.device(device)
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        return int(free)
    if device.type != "cpu":
        return None
    memory = _meminfo_available()
    if memory is None:
        try:
            memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, OSError, ValueError):
            return None
    limit = _cgroup_limit()
    return memory if limit is None else min(memory, limit)


def format_bytes(size: int) -> str:
    """``size`` in binary units, one decimal: ``"160.0 GiB"``."""
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if value < 1024 or unit == "TiB":
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------- the parts
def _parts(cfg: TrainConfig) -> list[Part]:
    env_class = ENVS[cfg.env.name]
    R, n, A = cfg.total_runs, cfg.robots, env_class.n_actions  # runs x grid points
    S = env_class.count_states(cfg.env)
    states = f"{S:,} states ({_states_source(cfg.env)})"
    dtype = torch.get_default_dtype()  # of tables, features, rewards and networks
    float_bytes = dtype.itemsize
    table = R * n * S * A * float_bytes
    evaluating = cfg.eval_interval > 0
    parts = []
    if isinstance(cfg.q, NeuralQConfig):
        parts += _network_parts(cfg, env_class, S, A, float_bytes)
    else:
        # The exact step's scratch: per-entry counts when an entry can repeat in a step (more
        # than one environment per run), and the TD-error sums of hysteresis.
        repeats = cfg.num_envs > 1 and cfg.algo.name != "reference"
        copies = 1 + repeats * (1 + (getattr(cfg.algo, "beta", None) is not None))
        scratch = "" if copies == 1 else f", x {copies}: the tables and the update's scratch"
        dtype_name = str(dtype).removeprefix("torch.")
        parts.append(
            Part(
                "Q tables",
                copies * table,
                f"runs={R} x robots={n} x {states} x {A} actions, {dtype_name}{scratch}",
                f"{_states_keys(cfg.env)}, robots or runs",
            )
        )
    if evaluating and hasattr(env_class, "reference_values"):
        # the evaluation scores the hand-coded policy too, as tables of its own
        parts.append(
            Part(
                "reference policy tables",
                table + S * REFERENCE_STATE_BYTES,
                f"built once for evaluation: runs={R} x robots={n} x {states} x {A} actions, "
                f"and {REFERENCE_STATE_BYTES} B per state while it is built",
                f"{_states_keys(cfg.env)}, robots or runs (or eval_interval=0: no evaluation)",
            )
        )
    per_env = ENV_BYTES + ROBOT_BYTES * n
    neighbors = getattr(cfg.algo, "correlation", None) == "neighbors"
    extra = NEIGHBOR_PAIR_BYTES * n * n if neighbors else 0
    parts.append(
        Part(
            "environments",
            cfg.num_envs * R * (per_env + extra),
            f"num_envs={cfg.num_envs} x runs={R}, {per_env + extra} B each with robots={n}",
            "num_envs, runs or robots",
        )
    )
    if evaluating:
        parts.append(
            Part(
                "evaluation environments",
                cfg.eval_envs * R * per_env,
                f"eval_envs={cfg.eval_envs} x runs={R}, {per_env} B each with robots={n}",
                "eval_envs or runs (or eval_interval=0: no evaluation)",
            )
        )
    return parts


def _network_parts(cfg: TrainConfig, env_class, S: int, A: int, float_bytes: int) -> list[Part]:
    """The replay buffer and, for the MLP (``q=mlp``), its weights and activations."""
    q, R, n = cfg.q, cfg.runs, cfg.robots
    index = cfg.env.encoding == "index"
    features = None if index else env_class.count_features(cfg.env)
    observation = INDEX_BYTES if index else features * float_bytes  # per robot
    # One transition of one run, as NeuralLearner stores it: observation and next observation,
    # waiting and next waiting (bool), action (int64), the next position (int64, [2]) where the
    # loss reads it (a dynamic f), reward (float), and per transition terminated, truncated
    # (bool) and the buffer's int64 index.
    correlation = getattr(cfg.algo, "correlation", None)  # a dynamic one is not a fixed matrix
    positions = 2 if correlation is not None and correlation not in MATRICES else 0
    transition = (
        n * (2 * observation + 2 + INDEX_BYTES * (1 + positions) + float_bytes) + 2 + INDEX_BYTES
    )
    parts = [
        Part(
            "replay buffer",
            q.buffer_size * R * transition,
            f"q.buffer_size={q.buffer_size} x runs={R} transitions of {transition} B",
            "q.buffer_size, runs or robots",
        )
    ]
    if not (hasattr(q, "depth") and hasattr(q, "num_cells")):
        return parts  # a network of one's own: its shape is its own
    inputs = S if index else features  # the one-hot state index, or the features
    widths = [inputs] + [q.num_cells] * q.depth + [A]
    weights = sum((a + 1) * b for a, b in pairwise(widths))  # each layer: weights and biases
    networks = R * (1 if getattr(q, "share_params", True) else n)
    encoding = f"env.encoding={cfg.env.encoding}: {inputs:,} inputs"
    parts.append(
        Part(
            "Q networks",
            NETWORK_COPIES * networks * weights * float_bytes,
            f"{networks} x {weights:,} weights ({encoding}), x {NETWORK_COPIES}: weights, "
            "target, gradients, Adam's two moments",
            "q.num_cells, q.depth or runs"
            + (" (or env.encoding=features: no one-hot input)" if index else ""),
        )
    )
    # Activations of one robot's forward pass: its input (a one-hot index is built as int64,
    # then as float: 12 B per state), the hidden layers (pre- and post-activation) and the
    # action values; for the largest batch: acting (num_envs), evaluating (eval_envs) or a
    # gradient step (online and target networks, the backward pass: 1.5 x q.batch_size).
    # Measured (CPU, peak RSS, one-hot of 10,001 states, 8 robots): acting 12 B per state and
    # robot-environment (num_envs=2048: 2.0 GB), a gradient step 16.3 B per state and
    # robot-sample (the slope over q.batch_size=256, 512, 1024); 18 here.
    per_sample = (12 * S if index else features * float_bytes) + 4 * q.num_cells * q.depth
    per_sample += 2 * A * float_bytes
    evaluation = cfg.eval_envs if cfg.eval_interval > 0 else 0
    samples = max(cfg.num_envs, evaluation, 3 * q.batch_size // 2)
    parts.append(
        Part(
            "network activations",
            samples * R * n * per_sample,
            f"{samples:,} samples (the most of num_envs, eval_envs and 1.5 x q.batch_size) x "
            f"runs={R} x robots={n} x {per_sample:,} B",
            "num_envs, q.batch_size, runs or robots"
            + (" (or env.encoding=features: no one-hot input)" if index else ""),
        )
    )
    return parts


#: The task options that set ``S``, in the order they are named (any task: those it has).
STATE_KEYS = ("grid_size", "observation", "layout")


def _states_source(env_cfg) -> str:
    """The keys that set ``S``, with their values."""
    keys = [k for k in STATE_KEYS if hasattr(env_cfg, k)]
    if "layout" in keys:
        return "env.layout"
    if keys:
        return ", ".join(f"env.{k}={getattr(env_cfg, k)}" for k in keys)
    return f"env={env_cfg.name}"


def _states_keys(env_cfg) -> str:
    """What to lower for fewer states."""
    if hasattr(env_cfg, "layout"):
        return "the map (env.layout)"
    if hasattr(env_cfg, "grid_size"):
        if getattr(env_cfg, "observation", "relative") != "relative":
            return "env.grid_size (or env.observation=relative)"
        return "env.grid_size"
    return "the states"


# ---------------------------------------------------------------------------- the host
def _meminfo_available() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (Linux), or None."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_limit() -> int | None:
    """The memory limit of this process's cgroup (v2 ``memory.max``, v1
    ``memory.limit_in_bytes``), or None where there is none to read."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit():  # "max" (v2) means no limit; v1 writes a huge number instead
            return int(text)
    return None
