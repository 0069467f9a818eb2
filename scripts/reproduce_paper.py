"""Regenerate the paper's experiments with the package's own training code.

    python scripts/reproduce_paper.py                 # full run (about 30 min on 2 cores)
    python scripts/reproduce_paper.py --quick         # a smoke test of every step
    python scripts/reproduce_paper.py --quick --steps 200   # shorter runs still (the tests)
    python scripts/reproduce_paper.py --seeds 5 algo.gamma=0.8   # overrides go to every run

Writes ``docs/figures/reproduction/*.png`` and ``docs/reproduction.md`` (``--out`` to change;
``--quick`` writes below ``--runs`` unless ``--out`` says otherwise),
and keeps every run's directory (TensorBoard events, summary.json) under ``--runs``
(``<runs>/<quick|full>/<experiment>/<env>/robots_<n>/<algo>/<overrides>/seed_<k>``, the layout
of ``python train.py`` below its ``runs/``):

- Fig. 2 / Fig. 3: mean dQ of two robots in the box-searching and box-pushing phases,
  alpha = gamma = 0.9, Boltzmann T = 1 (``preset=paper``);
- Fig. 4: tasks finished per 1000 steps on the box task, with the paper's settings and with the
  package's tuned default, against the BFS optimum;
- Fig. 7: captures per 1000 steps for 2, 4 and 8 robots on the moving target, one environment
  per run as in the paper, 100k steps (as far as the paper's figure goes), against the
  hand-coded chaser; the paper's settings and the package's annealing DCM default;
- DCM next to IQL and VDN everywhere, several seeds, 95 % bootstrap bands;
- every learner's saved table played greedily (five evaluations per run, the last at its end)
  next to its training rate;
- a table of the paper's claims next to what was measured.

The seeds are 5, 6, ... (``--first-seed``): the package's defaults were tuned on seeds 0-4, so
the report is on seeds no setting was chosen on. Each curve's seeds train as ``runs=<seeds>``
in one process, each run exactly what it would be alone.

Any Hydra override of ``python train.py`` (``key=value``) is applied to every run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
# So that `python scripts/reproduce_paper.py` also runs from a checkout that was not installed
# (`pip install -e .` makes this a no-op); the worker processes re-import this file.
sys.path.insert(0, str(ROOT))

from dcm_torchrl.figures import new_figure, save_figure  # noqa: E402
from dcm_torchrl.io import report_dir, write_text  # noqa: E402
from dcm_torchrl.results import RunGroup, find_summaries, group_runs  # noqa: E402
from dcm_torchrl.stats import bootstrap_mean_band, curve_tail  # noqa: E402

ALGOS = ("dcm", "iql", "vdn")
#: The report's "final" level and its oscillation use the last 20 % of a curve.
TAIL_FRACTION = 0.2
#: "then stable": the last 20 % of a curve within 5 % of the 20 % before it.
STABLE = 0.05


@dataclass(frozen=True)
class Job:
    """One training run: a name for the experiment and the overrides of ``python train.py``."""

    experiment: str
    overrides: tuple[str, ...]


FIRST_SEED = 5  # seeds 0-4 tuned the defaults; the report is on the next ones
EVALUATIONS = 5  # greedy evaluations per run, evenly spaced, the last at its end


@dataclass
class Plan:
    seeds: int
    moving_steps: int
    box_steps: int
    first_seed: int = FIRST_SEED
    robots: tuple[int, ...] = (2, 4, 8)
    jobs: list[Job] = field(default_factory=list)


def make_plan(
    quick: bool,
    seeds: int | None,
    extra: list[str],
    steps: int | None = None,
    first_seed: int = FIRST_SEED,
) -> Plan:
    """The experiments; ``quick`` shrinks every run so the whole pipeline runs in about a minute.

    ``steps`` sets the length of every run (default: 100000 on the moving target, 30000 on the
    box task; quick: 600). One job trains a curve's seeds ``first_seed, first_seed + 1, ...``
    as ``runs=<seeds>``.
    """
    plan = Plan(
        seeds=seeds or (2 if quick else 3),
        moving_steps=steps or (600 if quick else 100_000),
        box_steps=steps or (600 if quick else 30_000),
        first_seed=first_seed,
    )
    common = ["progress=false", "log_interval=100" if quick else "log_interval=1000"]
    seeding = [f"runs={plan.seeds}", f"seed={first_seed}"]

    def job(experiment: str, env: str, algo: str, n: int, steps: int, *choice: str) -> Job:
        evaluate = f"eval_interval={max(1, steps // EVALUATIONS)}"
        head = (f"env={env}", f"algo={algo}", f"robots={n}")
        # Fig. 7 runs one environment per run, as the paper does.
        batching = ("num_envs=1",) if env == "moving_target" else ()
        body = (*batching, f"total_steps={steps}", *choice, evaluate, *seeding, *common, *extra)
        return Job(experiment, (*head, *body))

    for algo in ALGOS + ("reference",):
        # Fig. 7 with the paper's settings (alpha = gamma = 0.9, T = 1), not the moving target's
        # DCM default, which anneals (issue 13); that default is its own experiment below.
        literal = ("preset=paper",) if algo != "reference" else ()
        for n in plan.robots:
            plan.jobs.append(job("fig7", "moving_target", algo, n, plan.moving_steps, *literal))
        for preset in ("paper", "tuned"):
            # Fig. 2-4: two robots on the box task, the paper's settings and the tuned ones.
            if algo == "reference" and preset == "tuned":
                continue
            paper = preset == "paper" and algo != "reference"  # the BFS policy learns nothing
            choice = ("preset=paper",) if paper else ()
            plan.jobs.append(job(f"box_{preset}", "box_pushing", algo, 2, plan.box_steps, *choice))
    for n in plan.robots:
        plan.jobs.append(job("fig7_default", "moving_target", "dcm", n, plan.moving_steps))
    return plan


def _completed(run_dir: Path, cfg) -> bool:
    """Whether every run of the job completed under ``run_dir`` (``--keep``)."""
    from dcm_torchrl.rundir import run_dirs

    for directory in run_dirs(run_dir, cfg):
        try:
            summary = json.loads((directory / "summary.json").read_text())
        except (OSError, ValueError):
            return False
        if not summary.get("completed") or summary.get("steps") != cfg.total_steps:
            return False
    return True


def run_job(job: Job, runs_dir: str, keep: bool = False) -> str:
    """Composes the config as ``python train.py <overrides>`` does and trains; returns the run
    directory: train.py's own layout (below its ``runs/``) under ``<runs_dir>/<experiment>``.
    With ``keep``, a job whose runs all completed already is not trained again."""
    from dcm_torchrl.compose import compose_config
    from dcm_torchrl.trainer import Trainer

    torch.set_num_threads(1)  # processes run in parallel; one thread each is fastest here
    composed = compose_config(job.overrides)
    run_dir = Path(runs_dir, job.experiment, *composed.run_dir.parts[1:])
    if keep and _completed(run_dir, composed.config):
        return f"{run_dir} (kept)"
    # No variant: the figures group the runs of an experiment by plain algorithm name.
    Trainer(composed.config).train(run_dir, env_label=composed.env_label)
    return str(run_dir)


# ---------------------------------------------------------------------------- figures
def _band(ax, steps, curves, label, color, linestyle="-"):
    mean, low, high = bootstrap_mean_band(torch.tensor(curves, dtype=torch.float64))
    ax.plot(
        steps, mean.numpy(), label=f"{label} (n={len(curves)})", color=color, linestyle=linestyle
    )
    ax.fill_between(steps, low.numpy(), high.numpy(), color=color, alpha=0.2)


COLORS = {
    "dcm": "tab:blue",
    "dcm (default)": "tab:purple",
    "iql": "tab:red",
    "vdn": "tab:green",
    "reference": "0.3",
}
#: Fig. 7's curves: (experiment, algorithm) -> label. "dcm" is the paper's settings.
FIG7_CURVES = {
    ("fig7", "dcm"): "dcm",
    ("fig7_default", "dcm"): "dcm (default)",
    ("fig7", "iql"): "iql",
    ("fig7", "vdn"): "vdn",
    ("fig7", "reference"): "reference",
}


def _finish(ax, title: str, ylabel: str | None = None) -> None:
    ax.set_title(title)
    ax.set_xlabel("environment steps")
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _plot_group(ax, g: RunGroup, label: str, reference_name: str) -> None:
    """One learner's band, or the reference policy's dashed line."""
    is_reference = label == "reference"
    _band(
        ax,
        g.steps,
        g.curves,
        reference_name if is_reference else label,
        COLORS.get(label, "k"),
        "--" if is_reference else "-",
    )


def _groups(runs_dir: Path, experiment: str, metric: str | None = None) -> dict[tuple, RunGroup]:
    groups = group_runs(find_summaries([runs_dir / experiment]), metric, TAIL_FRACTION)
    return {(g.env, g.robots, g.label): g for g in groups}


def figure_dq(runs_dir: Path, out: Path) -> dict:
    """Fig. 2 and 3: signed and absolute mean dQ per phase, paper settings, two robots."""
    fig, axes = new_figure(2, 2, figsize=(11, 7), sharex=True)
    facts = {}
    for col, phase in enumerate(("search", "push")):
        for row, kind in enumerate(("dq_mean", "dq_abs_mean")):
            ax = axes[row][col]
            metric = f"{phase}/{kind}"
            for (_, _, label), g in sorted(_groups(runs_dir, "box_paper", metric).items()):
                if label == "reference":
                    continue
                _band(ax, g.steps, g.curves, label, COLORS.get(label, "k"))
                c = torch.tensor(g.curves)
                facts[(label, metric)] = (c[:, :2].nanmean().item(), c[:, -2:].nanmean().item())
            ax.axhline(0.0, color="k", linewidth=0.6)
            _finish(ax, f"{phase} phase: mean {'|dQ|' if 'abs' in kind else 'dQ'}")
    fig.suptitle("Fig. 2 / 3: mean dQ of two robots, box task, alpha = gamma = 0.9, T = 1")
    fig.tight_layout()
    save_figure(fig, out / "fig2_fig3_dq.png", tight=False)
    return facts


def figure_tasks(runs_dir: Path, out: Path) -> dict:
    """Fig. 4: tasks per 1000 steps, paper settings vs tuned defaults, with the BFS line."""
    fig, axes = new_figure(1, 2, figsize=(11, 3.8), sharey=True)
    facts = {}
    for ax, experiment, title in zip(
        axes,
        ("box_paper", "box_tuned"),
        ("paper settings (preset=paper)", "tuned default"),
        strict=True,
    ):
        for (_, _, label), g in sorted(_groups(runs_dir, experiment).items()):
            _plot_group(ax, g, label, "BFS")
            facts[(experiment, label)] = sum(g.finals) / len(g.finals)
        _finish(ax, f"Fig. 4: box task, {title}", "tasks per 1000 steps")
    fig.tight_layout()
    save_figure(fig, out / "fig4_tasks.png", tight=False)
    return facts


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def curve_facts(g: RunGroup) -> dict:
    """What the claims are judged on, from a group's curves (seeds' mean) and greedy finals.

    ``half_step``: the first logged step at which the mean curve reaches half its final level;
    ``oscillation``: relative std of the last 20 % of the mean curve; ``still_rising``: the
    final level's relative gain over the 20 % of the run before it (a curve that is "stable"
    has none); ``greedy``: the saved tables played greedily at the end (mean over seeds, and
    the worst seed), with each seed's % of the reference on the same evaluation env.
    """
    mean = torch.tensor(g.curves, dtype=torch.float64).mean(0)
    final = _mean(g.finals)
    half = next((s for s, v in zip(g.steps, mean.tolist(), strict=True) if v >= final / 2), None)
    values = mean.tolist()
    tail = torch.tensor(curve_tail(values, TAIL_FRACTION, minimum=2), dtype=mean.dtype)
    k = len(tail)
    before = torch.tensor(values[-2 * k : -k] or [float("nan")], dtype=mean.dtype)
    percent = [
        100 * a / b for a, b in zip(g.greedy, g.greedy_reference, strict=True) if b == b and b > 0
    ]
    return {
        "final": final,
        "half_step": half,
        "oscillation": (tail.std() / tail.mean().clamp_min(1e-9)).item(),
        "still_rising": ((tail.mean() - before.mean()) / tail.mean().clamp_min(1e-9)).item(),
        "greedy": _mean(g.greedy),
        "greedy_worst": min(g.greedy) if g.greedy else None,
        "greedy_percent": percent,
        "seeds": list(g.seeds),
    }


def figure_captures(runs_dir: Path, out: Path, robots) -> dict:
    """Fig. 7: captures per 1000 steps for 2, 4, 8 robots, one environment per run."""
    fig, axes = new_figure(1, len(robots), figsize=(5 * len(robots), 3.8))
    groups = {
        (experiment, *key): g
        for experiment in ("fig7", "fig7_default")
        for key, g in _groups(runs_dir, experiment).items()
    }
    facts = {}
    for ax, n in zip(axes, robots, strict=True):
        for (experiment, algo), label in FIG7_CURVES.items():
            g = groups.get((experiment, "moving_target", n, algo))
            if g is None:
                continue
            _plot_group(ax, g, label, "chaser")
            facts[(n, label)] = curve_facts(g)
        _finish(ax, f"Fig. 7: {n} robots, one environment", "captures per 1000 steps")
    fig.tight_layout()
    save_figure(fig, out / "fig7_captures.png", tight=False)
    return facts


# ---------------------------------------------------------------------------- report
def write_report(
    plan: Plan,
    dq: dict,
    tasks: dict,
    captures: dict,
    doc: Path,
    figures: Path,
    command: str,
    minutes: float,
) -> None:
    rel = figures.relative_to(doc.parent) if figures.is_relative_to(doc.parent) else figures
    lines = [
        "# Reproduction of the paper's experiments",
        "",
        f"Made by `{command}` ({plan.seeds} seeds per curve, seeds {plan.first_seed}-"
        f"{plan.first_seed + plan.seeds - 1}, none of which tuned a default; moving target "
        f"{plan.moving_steps} steps with one environment per run; box task {plan.box_steps} "
        f"steps with 16 environments per run; {len(plan.jobs)} jobs of {plan.seeds} runs each "
        f"in {minutes:.1f} minutes of wall time on {_machine()}"
        f"{', not counting the jobs --keep kept' if '--keep' in command else ''}). "
        "Bands are 95 % bootstrap "
        'intervals of the mean over seeds. "Greedy" is the saved table played greedily at the '
        "end of the run (16 environments, 1000 joint steps) against the reference on the same "
        "evaluation env. Rerun the command to regenerate this page and its figures.",
        "",
        f"![Fig. 2 and 3]({rel}/fig2_fig3_dq.png)",
        "",
        f"![Fig. 4]({rel}/fig4_tasks.png)",
        "",
        f"![Fig. 7]({rel}/fig7_captures.png)",
        "",
        "## The paper's claims next to the measurements",
        "",
        "| paper says | measured here | agree? |",
        "|---|---|---|",
    ]

    def fmt(x):
        return "n/a" if x is None else f"{x:.1f}"

    # Fig. 7 claims.
    for n in plan.robots:
        c = captures.get((n, "dcm"))
        ref = captures.get((n, "reference"))
        if c is None:
            continue
        rises = c["half_step"] is not None and 5_000 <= c["half_step"] <= 40_000
        stable = abs(c["still_rising"]) < STABLE
        lines.append(
            f"| Fig. 7, {n} robots: captures low at first, rising around 20k steps, then stable | "
            f"DCM reaches half its final level at step {c['half_step']}, final {fmt(c['final'])} "
            f"per 1000 steps (chaser {fmt(ref['final'] if ref else None)}); the last 20 % of the "
            f"run is {100 * c['still_rising']:+.1f} % on the 20 % before it | "
            f"{'yes' if rises and stable else 'no: still rising' if rises else 'no'} |"
        )
        if c["greedy"] is not None:
            worst = min(c["greedy_percent"], default=None)
            lines.append(
                f"| (implicit) Fig. 7, {n} robots: the learned tables do what the curve shows | "
                f"played greedily at the end: {fmt(c['greedy'])} per 1000 steps (worst seed "
                f"{fmt(c['greedy_worst'])}; {fmt(worst)} % of the chaser), against a training "
                f"rate of {fmt(c['final'])} | "
                f"{'yes' if c['greedy'] >= 0.95 * c['final'] else 'no'} |"
            )
        lines.append(
            f"| Fig. 7, {n} robots: converged with small oscillations | relative std of the last "
            f"20 % of the mean curve: {c['oscillation']:.2f} | "
            f"{'yes' if c['oscillation'] < 0.1 else 'no'} |"
        )
    for n in plan.robots:
        d, i = captures.get((n, "dcm")), captures.get((n, "iql"))
        if d and i:
            lines.append(
                f"| (implicit) DCM's correlation helps, {n} robots | final DCM {fmt(d['final'])} vs "
                f"IQL {fmt(i['final'])} | {'yes' if d['final'] > 1.02 * i['final'] else 'no'} |"
            )
    # Fig. 2-3 claims.
    for phase in ("search", "push"):
        first, last = dq.get(("dcm", f"{phase}/dq_abs_mean"), (None, None))
        if first is None:
            continue
        lines.append(
            f"| Fig. {2 if phase == 'search' else 3}: mean dQ of the {phase} phase decays to zero | "
            f"DCM mean abs dQ {fmt(first)} in the first windows, {fmt(last)} in the last | "
            f"{'yes' if last < 0.2 * first else 'no'} |"
        )
    paper_dcm = tasks.get(("box_paper", "dcm"))
    tuned_dcm = tasks.get(("box_tuned", "dcm"))
    bfs = tasks.get(("box_paper", "reference"))
    lines.append(
        "| Fig. 4 / text: the robots learn to find the box and push it to the exit along a "
        f"shortest path | with the paper's settings DCM finishes {fmt(paper_dcm)} tasks per 1000 "
        f"steps at the end (BFS {fmt(bfs)}); with the tuned default {fmt(tuned_dcm)} | "
        f"{'yes' if paper_dcm and bfs and paper_dcm > 0.8 * bfs else 'no, not with its settings'} |"
    )
    lines += ["", *final_table(plan, captures, fmt)]
    lines += [
        "",
        "How to read it: dQ decaying to zero is what any loop that stops changing its values "
        "shows, including one that never finishes a task; the box rows show exactly that with the "
        "paper's settings. See [theory](theory.md) for what the convergence theorem does and does "
        "not guarantee, and [results](results.md) for the measurements behind the tuned defaults.",
        "",
    ]
    write_text(doc, "\n".join(lines))


def final_table(plan: Plan, captures: dict, fmt) -> list[str]:
    """Fig. 7 at the end of the runs: each learner's training rate next to its saved table."""
    lines = [
        "## Fig. 7 at the end: training rate and the saved table",
        "",
        '"dcm" is DCM with the paper\'s settings (`preset=paper`), "dcm (default)" the '
        "package's moving-target default (step size 0.9 -> 0.1 and temperature 1 -> 0.1 over the "
        "run; [algorithm](algorithm.md)). Per 1000 steps, mean over seeds; greedy % of the "
        "chaser per seed.",
        "",
        "| robots | learner | training, final | greedy at the end (worst seed) | greedy % of the "
        "chaser, per seed |",
        "|---:|---|---|---|---|",
    ]
    for n in plan.robots:
        for label in FIG7_CURVES.values():
            c = captures.get((n, label))
            if c is None or label == "reference":
                continue
            percent = ", ".join(f"{p:.0f}" for p in c["greedy_percent"]) or "n/a"
            lines.append(
                f"| {n} | {label} | {fmt(c['final'])} | {fmt(c['greedy'])} "
                f"({fmt(c['greedy_worst'])}) | {percent} |"
            )
        ref = captures.get((n, "reference"))
        if ref is not None:
            lines.append(f"| {n} | chaser | {fmt(ref['final'])} | {fmt(ref['greedy'])} | - |")
    return lines


def _machine() -> str:
    import os

    return f"{os.cpu_count()} CPU cores, torch {torch.__version__}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny runs: check the pipeline, not the paper"
    )
    parser.add_argument(
        "--seeds", type=int, default=None, help="seeds per curve (default 3; quick: 2)"
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps of every run (default: moving target 100000, box task 30000; quick: 600)",
    )
    parser.add_argument(
        "--first-seed",
        type=int,
        default=FIRST_SEED,
        help=f"the first seed (default {FIRST_SEED}: seeds 0-4 tuned the defaults)",
    )
    parser.add_argument("--jobs", type=int, default=2, help="training processes in parallel")
    parser.add_argument(
        "--keep",
        action="store_true",
        help="keep the jobs whose runs completed under --runs (after an interrupted run); "
        "they were trained by the code of that time",
    )
    parser.add_argument(
        "--runs", type=Path, default=ROOT / "runs" / "reproduction", help="run directories"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="writes <out>/reproduction.md and <out>/figures/reproduction/ (default docs/; "
        "--quick: <runs>/quick_report, never the tracked report)",
    )
    parser.add_argument("overrides", nargs="*", help="Hydra overrides applied to every run")
    args = parser.parse_args(argv)

    plan = make_plan(args.quick, args.seeds, args.overrides, args.steps, args.first_seed)
    runs_dir = args.runs / ("quick" if args.quick else "full")
    out = report_dir(args.out, args.runs, args.quick, tracked=ROOT / "docs")
    print(
        f"{len(plan.jobs)} jobs of {plan.seeds} runs, {args.jobs} at a time, into {runs_dir}",
        flush=True,
    )
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for k, run_dir in enumerate(
            pool.map(
                run_job, plan.jobs, [str(runs_dir)] * len(plan.jobs), [args.keep] * len(plan.jobs)
            ),
            1,
        ):
            print(f"[{k}/{len(plan.jobs)}] {run_dir}", flush=True)
    figures = out / "figures" / "reproduction"
    dq = figure_dq(runs_dir, figures)
    tasks = figure_tasks(runs_dir, figures)
    captures = figure_captures(runs_dir, figures, plan.robots)
    command = "python scripts/reproduce_paper.py" + (" --quick" if args.quick else "")
    command += f" --steps {args.steps}" if args.steps else ""
    command += f" --first-seed {args.first_seed}" if args.first_seed != FIRST_SEED else ""
    command += " --keep" if args.keep else ""
    command += "".join(f" {o}" for o in args.overrides)
    minutes = (time.perf_counter() - start) / 60
    write_report(plan, dq, tasks, captures, out / "reproduction.md", figures, command, minutes)
    print(f"wrote {out / 'reproduction.md'} and {figures}/*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
