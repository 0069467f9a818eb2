"""Reading finished runs back and comparing them: tables and learning-curve plots.

A run is any directory with a ``summary.json`` written by the trainer. Runs are grouped by
``(env, robots, label)``, where ``label`` is the algorithm plus whatever overrides set the run
apart (e.g. ``dcm[algo.waiting=learn]``); the seeds of a group are its samples.
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from dcm_torchrl.figures import colormap, new_figure, save_figure
from dcm_torchrl.rundir import MOVING_ASIDE, PREVIOUS
from dcm_torchrl.stats import (
    FINAL_FRACTION,
    bootstrap_mean_band,
    final_value,
    fisher_exact,
    iqm,
    stratified_bootstrap_ci,
)


@dataclass
class RunGroup:
    env: str
    robots: int
    label: str
    metric: str
    steps: list[int] = field(default_factory=list)
    curves: list[list[float]] = field(default_factory=list)  # one per seed
    finals: list[float] = field(default_factory=list)  # one per seed: mean of the curve's tail
    means: list[float] = field(default_factory=list)  # one per seed: mean of the whole curve
    seeds: list[int] = field(default_factory=list)
    diverged: list[str] = field(default_factory=list)  # run dirs left out: diverged runs
    # one per seed that was evaluated at its end: the frozen table played greedily
    greedy: list[float] = field(default_factory=list)  # successes per 1000 steps
    greedy_success: list[float] = field(default_factory=list)  # success rate of its episodes
    # the env's reference policy on the same evaluation env (NaN where it has none)
    greedy_reference: list[float] = field(default_factory=list)


#: The keys a ``summary.json`` must have to be compared.
SUMMARY_KEYS = ("env", "robots", "algo", "seed", "history", "success_metric")


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def find_summaries(paths, warn: Callable[[str], None] = _warn) -> list[dict]:
    """Every ``summary.json`` under ``paths`` (files or directories), with its directory.

    A file reached through two paths (``S`` and ``S/moving_target``) counts once: duplicates
    would count a seed twice and narrow the intervals. A file that cannot be read (empty,
    truncated, not a summary) is skipped with a ``warn`` line naming it, and the rest is read.
    """
    found, seen = [], set()
    for path in map(Path, paths):
        files = [path] if path.is_file() else sorted(path.rglob("summary.json"))
        # a run kept aside by a rerun (rundir.PREVIOUS) has been replaced, or is being
        files = [f for f in files if f == path or f.parent.name not in (PREVIOUS, MOVING_ASIDE)]
        for f in files:
            real = f.resolve()
            if real in seen:
                continue
            seen.add(real)
            try:
                summary = json.loads(f.read_text())
                missing = [k for k in SUMMARY_KEYS if k not in summary]
                if missing:
                    raise ValueError(f"not a run summary (no {', '.join(missing)})")
            except (OSError, ValueError) as err:  # JSONDecodeError is a ValueError
                warn(f"skipping {f}: {err}")
                continue
            summary["run_dir"] = str(f.parent)
            found.append(summary)
    return found


def group_runs(
    summaries: list[dict],
    metric: str | None = None,
    final_fraction: float = FINAL_FRACTION,
    warn: Callable[[str], None] = _warn,
) -> list[RunGroup]:
    """Completed runs grouped by ``(env, robots, label)``; an aggregate of several runs
    (``log_runs=aggregate``: its curves are means already) is left out, with a ``warn`` line,
    so that it is not counted as one more seed."""
    groups: dict[tuple, RunGroup] = {}
    for s in summaries:
        # A diverged run counts, in its row, whether it trained on or stopped there
        # (on_divergence=stop: not completed); an interrupted or unfinished one does not.
        diverged = s.get("diverged_at") is not None
        if not s.get("completed", False) and not (diverged and not s.get("interrupted")):
            continue
        if "run_seeds" in s:
            warn(
                f"skipping {s['run_dir']}: an aggregate of {len(s['run_seeds'])} runs, not one "
                "seed (train with log_runs=separate to compare seeds)"
            )
            continue
        key_metric = metric or s["success_metric"]
        history = s["history"]
        if key_metric.startswith(
            "eval/"
        ):  # greedy-evaluation curves, e.g. eval/tasks_per_1000_steps
            history = {
                k if k == "step" else f"eval/{k}": v for k, v in s.get("eval_history", {}).items()
            }
        if key_metric not in history:
            raise KeyError(
                f"metric {key_metric!r} not in {s['run_dir']}/summary.json; have {sorted(history)}"
            )
        key = (s["env"], s["robots"], s.get("label", s["algo"]))
        g = groups.setdefault(key, RunGroup(*key, metric=key_metric))
        curve = [float("nan") if v is None else v for v in history[key_metric]]  # null = NaN
        if diverged or any(map(math.isinf, curve)):
            # Kept out of the statistics, counted in the row. (A NaN point alone is no sign of
            # divergence: a dQ window without updates is NaN by design.)
            g.diverged.append(s["run_dir"])
            continue
        if g.steps and history["step"] != g.steps:
            raise ValueError(
                f"runs of {key} log at different steps; compare runs of the same length"
            )
        g.steps = history["step"]
        g.curves.append(curve)
        g.finals.append(final_value(curve, final_fraction))
        g.means.append(sum(curve) / len(curve))
        g.seeds.append(s["seed"])
        final = s.get("final", {})
        greedy = final.get(f"eval/{s['success_metric']}")
        if greedy is not None:
            g.greedy.append(float(greedy))
            rate = final.get("eval/success_rate")
            g.greedy_success.append(float("nan") if rate is None else float(rate))
            reference = final.get(f"eval/reference_{s['success_metric']}")
            g.greedy_reference.append(float("nan") if reference is None else float(reference))
    return [groups[k] for k in sorted(groups)]


def table_rows(groups: list[RunGroup]) -> list[dict]:
    rows = []
    nan = (float("nan"),) * 3
    for g in groups:
        finals = torch.tensor(g.finals, dtype=torch.float64)
        means = torch.tensor(g.means, dtype=torch.float64)
        # A group whose runs all diverged has a row that says so, and no statistics.
        point, low, high = stratified_bootstrap_ci(finals) if g.finals else nan
        run_point, run_low, run_high = stratified_bootstrap_ci(means) if g.means else nan
        rows.append(
            {
                "env": g.env,
                "robots": g.robots,
                "label": g.label,
                "seeds": len(g.finals),
                "diverged": len(g.diverged),
                "metric": g.metric,
                "iqm": point,
                "ci_low": low,
                "ci_high": high,
                "mean": finals.mean().item(),  # NaN for no runs
                "std": 0.0 if len(finals) == 1 else finals.std().item(),
                "run_iqm": run_point,
                "run_ci_low": run_low,
                "run_ci_high": run_high,
                # the saved policy: the frozen table played greedily at the end of each run
                "greedy_iqm": iqm(torch.tensor(g.greedy, dtype=torch.float64)).item()
                if g.greedy
                else float("nan"),
                "greedy_worst": min(g.greedy) if g.greedy else float("nan"),
                "greedy_success_rate": (
                    sum(g.greedy_success) / len(g.greedy_success)
                    if g.greedy_success
                    else float("nan")
                ),
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    """A markdown table: final performance, and the mean over the whole run (learning speed)."""
    lines = [
        "| env | robots | algorithm | seeds | final IQM [95% CI] | final mean ± std | whole-run IQM [95% CI] "
        "| greedy at the end: IQM (worst seed) | greedy success rate |",
        "|---|---:|---|---:|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = f"{r['seeds']} (+{r['diverged']} diverged)" if r.get("diverged") else r["seeds"]
        lines.append(
            f"| {r['env']} | {r['robots']} | {r['label']} | {seeds} | "
            f"{r['iqm']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {r['mean']:.1f} ± {r['std']:.1f} | "
            f"{r['run_iqm']:.1f} [{r['run_ci_low']:.1f}, {r['run_ci_high']:.1f}] | "
            f"{_greedy_cell(r)} | {_rate_cell(r.get('greedy_success_rate'))} |"
        )
    return "\n".join(lines)


def _greedy_cell(row: dict) -> str:
    value = row.get("greedy_iqm", float("nan"))
    if value != value:  # no evaluation at the end (eval_interval=0)
        return "-"
    return f"{value:.1f} ({row['greedy_worst']:.1f})"


def _rate_cell(value) -> str:
    return "-" if value is None or value != value else f"{value:.3f}"


def plot_curves(groups: list[RunGroup], path: Path, title: str = "") -> Path:
    """Learning curves, one panel per (env, robots), mean over seeds with a 95 % bootstrap band."""
    panels = defaultdict(list)
    for g in groups:
        if g.curves:  # a group whose runs all diverged has nothing to draw
            panels[(g.env, g.robots)].append(g)
    keys = sorted(panels) or [("no finite runs", 0)]
    fig, axes = new_figure(
        1, len(keys), figsize=(max(7, 5 * len(keys)), 3.8), squeeze=False, sharey=False
    )
    labels = sorted({g.label for g in groups})
    colors = {label: colormap()(i % 10) for i, label in enumerate(labels)}
    for ax, key in zip(axes[0], keys, strict=True):
        for g in panels[key]:
            mean, low, high = bootstrap_mean_band(torch.tensor(g.curves))
            reference = g.label == "reference"
            style = {"linestyle": "--", "color": "0.3"} if reference else {"color": colors[g.label]}
            ax.plot(g.steps, mean.numpy(), label=f"{g.label} (n={len(g.curves)})", **style)
            ax.fill_between(g.steps, low.numpy(), high.numpy(), color=style["color"], alpha=0.2)
        ax.set_title(f"{key[0]}, {key[1]} robots")
        ax.set_xlabel("environment steps")
        ax.set_ylabel(panels[key][0].metric.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    return path


# ---------------------------------------------------------------------- per seed, and Fisher's test
#: "Within 20 % of the optimum": the greedy policy's mean steps to finish a task at most this
#: many times the shortest (BFS) solution.
WITHIN_OPTIMUM = 1.2


def finishes_tasks(group: RunGroup) -> tuple[int, int]:
    """``(seeds whose greedy policy finishes tasks at the end, seeds evaluated at the end)``:
    a seed counts when its frozen tables, played greedily, score more than 0 on the success
    metric (tasks or captures per 1000 steps)."""
    return sum(1 for v in group.greedy if v > 0), len(group.greedy)


def fisher_rows(groups: list[RunGroup], label_a: str, label_b: str) -> list[dict]:
    """Fisher's exact test (two-sided) on "seeds whose greedy policy finishes tasks" between two
    labels, per (env, robots) that has both; diverged runs (no greedy value) are left out."""
    by_key = {(g.env, g.robots, g.label): g for g in groups}
    rows = []
    for env, robots in sorted({(g.env, g.robots) for g in groups}):
        a, b = by_key.get((env, robots, label_a)), by_key.get((env, robots, label_b))
        if a is None or b is None:
            continue
        (ka, na), (kb, nb) = finishes_tasks(a), finishes_tasks(b)
        p = fisher_exact([[ka, na - ka], [kb, nb - kb]])
        rows.append({"env": env, "robots": robots, "a": label_a, "b": label_b,
                     "a_finish": ka, "a_seeds": na, "b_finish": kb, "b_seeds": nb, "p": p})  # fmt: skip
    return rows


def format_fisher(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        lines.append(
            f"{r['env']}, {r['robots']} robots: seeds whose greedy policy finishes tasks at the "
            f"end: {r['a']} {r['a_finish']} of {r['a_seeds']}, {r['b']} {r['b_finish']} of "
            f"{r['b_seeds']}; Fisher exact test (two-sided) p = {r['p']:.2g}"
        )
    return "\n".join(lines)


def per_seed_rows(summaries: list[dict]) -> list[dict]:
    """Per (env, robots, label): each seed's greedy evaluation at the end (success metric, and
    mean steps to finish a task over the shortest solution: NaN where none finished, None where
    the env has no shortest solution), for the completed single-seed runs that did not diverge."""
    groups: dict[tuple, dict[int, tuple[float, float]]] = defaultdict(dict)
    for s in summaries:
        if not s.get("completed", False) or "run_seeds" in s or s.get("diverged_at") is not None:
            continue
        final = s.get("final", {})
        greedy = final.get(f"eval/{s['success_metric']}")
        if greedy is None:
            continue
        ratio = None  # the env has no shortest solution (the moving target)
        if "eval/steps_to_finish_over_shortest" in final:
            value = final["eval/steps_to_finish_over_shortest"]
            ratio = float("nan") if value is None or not greedy > 0 else float(value)
        groups[(s["env"], s["robots"], s.get("label", s["algo"]))][s["seed"]] = (greedy, ratio)
    rows = []
    for (env, robots, label), seeds in sorted(groups.items()):
        ordered = [seeds[k] for k in sorted(seeds)]
        ratios = [r for _, r in ordered]
        known = [r for r in ratios if r is not None]
        within = sum(1 for r in known if r <= WITHIN_OPTIMUM + 1e-9) if known else None
        rows.append({"env": env, "robots": robots, "label": label, "seeds": sorted(seeds),
                     "greedy": [g for g, _ in ordered], "ratio": ratios,
                     "within": within})  # fmt: skip
    return rows


def format_per_seed(rows: list[dict]) -> str:
    lines = [
        "| env | robots | algorithm | seeds | greedy at the end, per seed | greedy steps / "
        f"shortest, per seed (- : no task finished) | within {WITHIN_OPTIMUM - 1:.0%} |",
        "|---|---:|---|---|---|---|---:|",
    ]
    for r in rows:
        seeds = _seed_range(r["seeds"])
        greedy = ", ".join(f"{g:.1f}" for g in r["greedy"])
        if r["within"] is None:  # no shortest solution to compare with
            ratio, within = "n/a", "n/a"
        else:
            ratio = ", ".join("-" if x is None or x != x else f"{x:.2f}" for x in r["ratio"])
            within = f"{r['within']} of {len(r['seeds'])}"
        lines.append(
            f"| {r['env']} | {r['robots']} | {r['label']} | {seeds} | {greedy} | {ratio} | "
            f"{within} |"
        )
    return "\n".join(lines)


def _seed_range(seeds: list[int]) -> str:
    """``5-14`` for consecutive seeds, else the list."""
    if len(seeds) > 1 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))
