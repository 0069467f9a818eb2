"""Regenerate the paper's experiments with the package's own training code.

    python scripts/reproduce_paper.py                 # full run (under 30 min on 2 cores)
    python scripts/reproduce_paper.py --quick         # a smoke test of every step
    python scripts/reproduce_paper.py --quick --steps 200   # shorter runs still (the tests)
    python scripts/reproduce_paper.py --seeds 5 algo.gamma=0.8   # overrides go to every run

Writes ``docs/figures/reproduction/*.png`` and ``docs/reproduction.md`` (``--out`` to change),
and keeps every run's directory (TensorBoard events, summary.json) under ``--runs``
(``<runs>/<quick|full>/<experiment>/<env>/robots_<n>/<algo>/<overrides>/seed_<k>``, the layout
of ``python train.py`` below its ``runs/``):

- Fig. 2 / Fig. 3: mean dQ of two robots in the box-searching and box-pushing phases,
  alpha = gamma = 0.9, Boltzmann T = 1 (``preset=paper``);
- Fig. 4: tasks finished per 1000 steps on the box task, with the paper's settings and with the
  package's tuned default, against the BFS optimum;
- Fig. 7: captures per 1000 steps for 2, 4 and 8 robots on the moving target, one environment
  per run as in the paper, against the hand-coded chaser;
- DCM next to IQL and VDN everywhere, several seeds, 95 % bootstrap bands;
- a table of the paper's claims next to what was measured.

Any Hydra override of ``python train.py`` (``key=value``) is applied to every run.
"""

from __future__ import annotations

import argparse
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
from dcm_torchrl.io import write_text  # noqa: E402
from dcm_torchrl.results import RunGroup, find_summaries, group_runs  # noqa: E402
from dcm_torchrl.stats import bootstrap_mean_band, curve_tail  # noqa: E402

ALGOS = ("dcm", "iql", "vdn")
#: The report's "final" level and its oscillation use the last 20 % of a curve.
TAIL_FRACTION = 0.2


@dataclass(frozen=True)
class Job:
    """One training run: a name for the experiment and the overrides of ``python train.py``."""

    experiment: str
    overrides: tuple[str, ...]


@dataclass
class Plan:
    seeds: int
    moving_steps: int
    box_steps: int
    robots: tuple[int, ...] = (2, 4, 8)
    jobs: list[Job] = field(default_factory=list)


def make_plan(quick: bool, seeds: int | None, extra: list[str], steps: int | None = None) -> Plan:
    """The experiments; ``quick`` shrinks every run so the whole pipeline runs in about a minute.

    ``steps`` sets the length of every run (default: 30000; quick: 600).
    """
    plan = Plan(
        seeds=seeds or (2 if quick else 3),
        moving_steps=steps or (600 if quick else 30_000),
        box_steps=steps or (600 if quick else 30_000),
    )
    common = ["progress=false", "log_interval=100" if quick else "log_interval=1000"]
    for seed in range(plan.seeds):
        for algo in ALGOS + ("reference",):
            # The paper's settings, not the moving target's DCM default (which anneals; issue 13).
            literal = ["preset=paper"] if algo != "reference" else []
            for n in plan.robots:
                # Fig. 7: one environment per run, the paper's alpha = gamma = 0.9, T = 1.
                plan.jobs.append(
                    Job(
                        "fig7",
                        (
                            "env=moving_target",
                            f"algo={algo}",
                            f"robots={n}",
                            "num_envs=1",
                            f"total_steps={plan.moving_steps}",
                            *literal,
                            "eval_interval=0",
                            f"seed={seed}",
                            *common,
                            *extra,
                        ),
                    )
                )
            for preset in ("paper", "tuned"):
                # Fig. 2-4: two robots on the box task, the paper's settings and the tuned ones.
                if algo == "reference" and preset == "tuned":
                    continue
                paper = preset == "paper" and algo != "reference"  # the BFS policy learns nothing
                choice = ["preset=paper"] if paper else []
                plan.jobs.append(
                    Job(
                        f"box_{preset}",
                        (
                            "env=box_pushing",
                            f"algo={algo}",
                            "robots=2",
                            f"total_steps={plan.box_steps}",
                            *choice,
                            "eval_interval=0",
                            f"seed={seed}",
                            *common,
                            *extra,
                        ),
                    )
                )
    return plan


def run_job(job: Job, runs_dir: str) -> str:
    """Composes the config as ``python train.py <overrides>`` does and trains; returns the run
    directory: train.py's own layout (below its ``runs/``) under ``<runs_dir>/<experiment>``."""
    from dcm_torchrl.compose import compose_config
    from dcm_torchrl.trainer import Trainer

    torch.set_num_threads(1)  # processes run in parallel; one thread each is fastest here
    composed = compose_config(job.overrides)
    run_dir = Path(runs_dir, job.experiment, *composed.run_dir.parts[1:])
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


COLORS = {"dcm": "tab:blue", "iql": "tab:red", "vdn": "tab:green", "reference": "0.3"}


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


def figure_captures(runs_dir: Path, out: Path, robots) -> dict:
    """Fig. 7: captures per 1000 steps for 2, 4, 8 robots, one environment per run."""
    fig, axes = new_figure(1, len(robots), figsize=(5 * len(robots), 3.8))
    groups = _groups(runs_dir, "fig7")
    facts = {}
    for ax, n in zip(axes, robots, strict=True):
        for label in (*ALGOS, "reference"):
            g = groups.get(("moving_target", n, label))
            if g is None:
                continue
            _plot_group(ax, g, label, "chaser")
            mean = torch.tensor(g.curves, dtype=torch.float64).mean(0)
            final = sum(g.finals) / len(g.finals)
            half = next(
                (s for s, v in zip(g.steps, mean.tolist(), strict=True) if v >= final / 2), None
            )
            tail = torch.tensor(
                curve_tail(mean.tolist(), TAIL_FRACTION, minimum=2), dtype=mean.dtype
            )
            facts[(n, label)] = {
                "final": final,
                "half_step": half,
                "oscillation": (tail.std() / tail.mean().clamp_min(1e-9)).item(),
            }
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
        f"Made by `{command}` ({plan.seeds} seeds per curve; moving target {plan.moving_steps} "
        f"steps with one environment per run; box task {plan.box_steps} steps with 16 "
        f"environments per run; {len(plan.jobs)} runs in {minutes:.1f} minutes of wall time on "
        f"{_machine()}). Bands are 95 % bootstrap intervals of the mean over seeds. "
        "Rerun the command to regenerate this page and its figures.",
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
        lines.append(
            f"| Fig. 7, {n} robots: captures low at first, rising around 20k steps, then stable | "
            f"DCM reaches half its final level at step {c['half_step']}, final {fmt(c['final'])} "
            f"per 1000 steps (chaser {fmt(ref['final'] if ref else None)}) | "
            f"{'yes' if c['half_step'] and 5_000 <= c['half_step'] <= 40_000 else 'partly'} |"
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
    lines += [
        "",
        "How to read it: dQ decaying to zero is what any loop that stops changing its values "
        "shows, including one that never finishes a task; the box rows show exactly that with the "
        "paper's settings. See [theory](theory.md) for what the convergence theorem does and does "
        "not guarantee, and [results](results.md) for the measurements behind the tuned defaults.",
        "",
    ]
    write_text(doc, "\n".join(lines))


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
        "--steps", type=int, default=None, help="steps of every run (default 30000; quick: 600)"
    )
    parser.add_argument("--jobs", type=int, default=2, help="training processes in parallel")
    parser.add_argument(
        "--runs", type=Path, default=ROOT / "runs" / "reproduction", help="run directories"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "docs",
        help="writes <out>/reproduction.md and <out>/figures/reproduction/",
    )
    parser.add_argument("overrides", nargs="*", help="Hydra overrides applied to every run")
    args = parser.parse_args(argv)

    plan = make_plan(args.quick, args.seeds, args.overrides, args.steps)
    runs_dir = args.runs / ("quick" if args.quick else "full")
    print(f"{len(plan.jobs)} runs, {args.jobs} at a time, into {runs_dir}", flush=True)
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for k, run_dir in enumerate(
            pool.map(run_job, plan.jobs, [str(runs_dir)] * len(plan.jobs)), 1
        ):
            print(f"[{k}/{len(plan.jobs)}] {run_dir}", flush=True)
    figures = args.out / "figures" / "reproduction"
    dq = figure_dq(runs_dir, figures)
    tasks = figure_tasks(runs_dir, figures)
    captures = figure_captures(runs_dir, figures, plan.robots)
    command = "python scripts/reproduce_paper.py" + (" --quick" if args.quick else "")
    command += f" --steps {args.steps}" if args.steps else ""
    command += "".join(f" {o}" for o in args.overrides)
    minutes = (time.perf_counter() - start) / 60
    write_report(plan, dq, tasks, captures, args.out / "reproduction.md", figures, command, minutes)
    print(f"wrote {args.out / 'reproduction.md'} and {figures}/*.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
