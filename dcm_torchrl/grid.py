"""A hyper-parameter sweep as one batched run: ``grid.<key>=[v1,v2,...]``.

    python train.py grid.algo.alpha=[0.1,0.5,0.9] grid.algo.correlation=[uniform,identity,self] runs=10

trains the 3 x 3 grid points x 10 seeds = 90 independent runs in one process, as one batch: the
environments of every run step in lockstep, the ``[R, n, S, A]`` tables are updated by one
scatter, and each number that tells the points apart (a step size, a discount, a temperature, a
correlation matrix) is a per-run tensor instead of a Python float. What PureJaxRL-style
vectorised training gives a single-agent user, for the paper's multi-robot learners.

The rules:

- **What may vary** (:data:`GRID_KEYS`): the numbers and matrices of an algorithm, which each
  run can hold on its own without changing any shape: ``alpha``, ``gamma``, ``beta``, the
  exploration value and its schedule's end, the step-size decay's end, the correlation matrix
  and its self weight. Every other key is refused, naming why: ``robots``, ``env.*`` and
  ``num_envs`` change the shapes of the batch; ``algo.waiting``, ``algo.exploration``,
  ``algo.step`` choose another code path; ``seed`` is what ``runs`` varies. Sweep those with
  Hydra's ``-m``.
- **Order**: the points are the cartesian product of the values, the first key outermost; run
  ``p * runs + r`` is point ``p`` with seed ``seed + r``.
- **Each run is the run it would be alone**: the same draws (its environments' keys come from its
  seed), the same updates, bit for bit (``tests/test_grid.py`` trains points of a grid alone and
  compares tables and curves).
- **Layout**: each (point, seed) logs in its own run directory, where ``python train.py <the
  same overrides> <key>=<value> ... seed=<seed>`` would write it (Hydra's override dirname with the
  point's values in place of the ``grid.`` keys), with the ``config.yaml`` and ``.hydra/`` of
  that single run. ``compare.py``, ``evaluate.py`` and TensorBoard see ordinary runs.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from dcm_torchrl.errors import ConfigError

#: The keys a grid may vary: per-run numbers and matrices of the tabular learners.
GRID_KEYS = (
    "algo.alpha",
    "algo.gamma",
    "algo.beta",
    "algo.temperature",
    "algo.temperature_final",
    "algo.epsilon",
    "algo.epsilon_final",
    "algo.alpha_final",
    "algo.correlation",
    "algo.self_weight",
)

#: Why a key cannot vary inside one batch (the start of the key -> the reason).
REFUSED = {
    "robots": "it changes the shapes of the batch (every table is [R, n, S, A])",
    "env.": "it changes the task, so the shapes of the batch (states, tables, environments)",
    "num_envs": "it changes the shapes of the batch",
    "eval_envs": "it changes the shapes of the evaluation batch",
    "seed": "the seeds of a grid are runs=<R> (seed, seed + 1, ...); set seed= for the first",
    "runs": "runs is the number of seeds of each grid point",
    "q.": "the network learners train through Adam, one optimiser for the batch",
    "algo.name": "each algorithm is its own code path",
    "algo.waiting": "the waiting mode chooses a code path, not a number",
    "algo.exploration": "the exploration policy chooses a code path, not a number",
    "algo.step": "VDN's step chooses a code path, not a number",
    "algo.radius": "correlation=neighbors is dynamic (recomputed every step), not a fixed matrix",
    "algo.anneal_steps": "a schedule's length is shared by the batch",
    "algo.alpha_anneal": "a schedule's length is shared by the batch",
}


def flat_grid(grid: Mapping) -> dict[str, list]:
    """``{"algo": {"alpha": [0.1, 0.5]}}`` -> ``{"algo.alpha": [0.1, 0.5]}`` (a single value
    is a list of one)."""
    out: dict[str, list] = {}

    def walk(node: Mapping, prefix: str) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, Mapping):
                walk(value, f"{name}.")
            else:
                out[name] = list(value) if isinstance(value, (list, tuple)) else [value]

    walk(grid, "")
    return out


def check_grid(grid: Mapping, algo) -> dict[str, list]:
    """The flat grid, once every key may vary and has values; ``ConfigError`` naming the key
    and why otherwise."""
    flat = flat_grid(grid)
    for key, values in flat.items():
        if key not in GRID_KEYS:
            reason = next((why for start, why in REFUSED.items() if key.startswith(start)), None)
            allowed = ", ".join(GRID_KEYS)
            detail = f": {reason}" if reason else ""
            raise ConfigError(
                f"grid.{key} cannot vary inside one batched run{detail}. A grid varies "
                f"{allowed}; sweep other keys with -m (e.g. -m {key}=...)"
            )
        field = key.split(".", 1)[1]
        if not any(f.name == field for f in dataclasses.fields(algo)):
            hint = ""
            if field in ("correlation", "self_weight"):
                hint = " (it is f = I; use algo=dcm with correlation=identity)"
            raise ConfigError(f"grid.{key}: algo={algo.name} has no {field}{hint}")
        if not values:
            raise ConfigError(f"grid.{key} has no values; give a list, e.g. grid.{key}=[a,b]")
        if field == "correlation" and "neighbors" in values:
            raise ConfigError(
                f"grid.{key}=neighbors is not allowed: it is dynamic (recomputed from the "
                "positions every step); a grid varies fixed matrices"
            )
    return flat


def grid_points(flat: Mapping[str, list]) -> list[dict[str, Any]]:
    """The cartesian product of the values, the first key outermost; ``[{}]`` for no grid."""
    keys = list(flat)
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*flat.values())]


def point_algo(algo, point: Mapping[str, Any]):
    """The algorithm config of one grid point, validated by its dataclass (a bad value is named
    with the point it came from)."""
    values = {key.split(".", 1)[1]: value for key, value in point.items()}
    try:
        return dataclasses.replace(algo, **values)
    except ValueError as error:
        where = ", ".join(f"{k}={v}" for k, v in point.items())
        raise ConfigError(f"grid point {where}: {error}") from None


def override_text(key: str, value: Any) -> str:
    """``key=value`` as a command line writes it (``null``, ``true``)."""
    if value is None or isinstance(value, bool):
        value = {None: "null", True: "true", False: "false"}[value]
    return f"{key}={value}"


def point_overrides(overrides: list[str], point: Mapping[str, Any]) -> list[str]:
    """The command line of one grid point run alone: ``overrides`` without the ``grid.`` ones,
    with the point's ``key=value`` (a key given both ways takes the point's value)."""
    keys = set(point)
    kept = [o for o in overrides if not _key(o).startswith("grid.") and _key(o) not in keys]
    return kept + [override_text(k, v) for k, v in point.items()]


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def override_dirname(
    overrides: list[str], exclude_keys: list[str], item_sep: str = ",", kv_sep: str = "="
) -> str:
    """Hydra's ``hydra.job.override_dirname`` of these overrides: sorted, the excluded keys
    left out, joined by ``item_sep``, with ``kv_sep`` for ``=`` (``hydra.job.config``)."""
    kept = sorted(o for o in overrides if _key(o) not in set(exclude_keys))
    return item_sep.join(kept).replace("=", kv_sep)


def point_dir(run_dir: Path, variant: str, point_variant: str, seed: int, first_seed: int) -> Path:
    """Where a grid point's run with ``seed`` logs, given the batch's own run directory.

    In the standard layout (``.../<variant>/seed_<first seed>``, Hydra's run and sweep
    directories) it is ``.../<point variant>/seed_<seed>``, where the point run alone would go;
    any other directory holds the points as ``<run_dir>/<point variant>/seed_<seed>``.
    """
    if run_dir.name == f"seed_{first_seed}":
        base = run_dir.parent
        if variant and base.name == variant:
            base = base.parent
        return (base / point_variant if point_variant else base) / f"seed_{seed}"
    return (run_dir / point_variant if point_variant else run_dir) / f"seed_{seed}"


def apply_grid(learner, algos: list, env, varied: set[str]) -> None:
    """Gives a tabular learner built for run 0's config the per-run values of ``algos`` (one
    config per independent run of ``env``, run-major): discount, step sizes and their decay,
    the exploration value and its schedule, and, when ``varied`` names a correlation key, one
    fixed matrix per run. What a run computes with them is what it computes alone."""
    from dcm_torchrl.algorithms import entry_rate, exploration_schedule, step_size_schedule
    from dcm_torchrl.objectives.correlation import RunCorrelation, make_correlation

    rows, n = env.envs_per_run, env.n_robots
    loss, update, policy = learner.loss, learner.update_rule, learner.policy
    dtype = learner.q_table.table.dtype
    gammas = torch.tensor([a.gamma for a in algos], dtype=dtype, device=env.device)
    loss.gamma = gammas.repeat_interleave(rows).unsqueeze(-1)  # [B, 1]: each row's run's
    alphas = [entry_rate(a, n) for a in algos]
    update.set_run_rates(
        alphas,
        [a.beta for a in algos],
        [step_size_schedule(a, alpha) for a, alpha in zip(algos, alphas, strict=True)],
        rows,
    )
    policy.set_run_values([exploration_schedule(a) for a in algos])
    if varied & {"algo.correlation", "algo.self_weight"}:
        matrices = torch.stack(
            [make_correlation(a.correlation, n, self_weight=a.self_weight).matrix for a in algos]
        )  # [R, n, n]
        loss.correlation = RunCorrelation(matrices.to(env.device), rows)


def default_point_variants(variant: str, points: list[dict[str, Any]]) -> list[str]:
    """Each point's variant when no Hydra job names them (the Trainer API): ``variant`` and the
    point's ``key=value`` items, sorted as Hydra sorts an override dirname."""
    out = []
    for point in points:
        items = [override_text(k, v) for k, v in point.items()]
        out.append(",".join(sorted([variant, *items] if variant else items)))
    return out


def grid_dirs(
    run_dir: Path, variant: str, point_variants: list[str], seeds: list[int]
) -> list[Path]:
    """The run directory of every (point, seed), point-major (see :func:`point_dir`)."""
    return [
        point_dir(run_dir, variant, pv, seed, seeds[0]) for pv in point_variants for seed in seeds
    ]
