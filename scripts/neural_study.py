"""Neural against tabular Q functions on the paper's tasks: the measurements of docs/neural.md.

    python scripts/neural_study.py                  # the full study (about 40 min on 2 cores)
    python scripts/neural_study.py --quick          # a smoke test of every step (the tests)
    python scripts/neural_study.py --report-only    # the report from the runs already trained

Every configuration trains ``--seeds`` independent runs in one process (``runs=R``, seeds 5,
6, ...: held out, the defaults were set on seeds 0-4) and logs each as its own run directory
under ``--runs`` (train.py's layout below its ``runs/``). Measured, per configuration:

- ``moving``: DCM, IQL and VDN, each with the tables (``q=table``, the state index) and with
  ``q=mlp`` (the env's float features), on the moving target with 2, 4 and 8 robots and the
  relative and the absolute observation, all at the same number of joint steps; the greedy
  policy is evaluated every ``eval_interval`` steps against the hand-coded chaser;
- ``table_long``: the tables on the relative observation at train.py's default length (20000
  steps), the number of steps the neural target is held to;
- ``absolute_long``: ``q=mlp`` IQL on the absolute observation for as many steps;
- ``box``: two robots on the box task, tables (the tuned presets) against ``q=mlp``, against the
  BFS optimum.

Writes ``<out>/neural_study.md`` (tables: IQM over seeds with a 95 % stratified-bootstrap
interval, the greedy policy as a percentage of the reference, wall time) and
``<out>/figures/neural/*.png`` (greedy curves).
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # runs from a checkout that was not installed, too

from dcm_torchrl.figures import new_figure, save_figure  # noqa: E402
from dcm_torchrl.io import report_dir, shown_path, write_text  # noqa: E402
from dcm_torchrl.results import find_summaries  # noqa: E402
from dcm_torchrl.stats import format_ci, iqm_ci  # noqa: E402

ALGOS = ("dcm", "iql", "vdn")
Q_FUNCTIONS = ("table", "mlp")
FIRST_SEED = 5  # held out: the defaults were chosen on seeds 0-4


@dataclass(frozen=True)
class Job:
    experiment: str
    overrides: tuple[str, ...]


def make_jobs(quick: bool, seeds: int, steps: int, box_steps: int, long_steps: int) -> list[Job]:
    robots = (2,) if quick else (2, 4, 8)
    common = (
        f"runs={seeds}",
        f"seed={FIRST_SEED}",
        "progress=false",
        f"log_interval={max(steps // 10, 1)}",
    )

    def job(experiment: str, length: int, *overrides: str) -> Job:
        """``length`` joint steps, evaluated greedily five times (1000 steps each)."""
        # quick: short evaluations and episodes (an evaluation plays the episodes it started to
        # their end), the pipeline is tested, not the numbers
        evaluation = (f"eval_interval={max(length // 5, 1)}", f"eval_steps={50 if quick else 1000}")
        if quick:
            evaluation += ("env.max_steps=50",)
        return Job(experiment, (*overrides, f"total_steps={length}", *common, *evaluation))

    # The moving target with the paper's alpha, gamma and T (preset=paper: the DCM default now
    # anneals them, issue 13), as the study's report says.
    paper = "preset=paper"
    jobs = [
        job("moving", steps, f"algo={a}", f"q={q}", f"robots={n}", f"env.observation={o}", paper)
        for o in ("relative", "absolute")
        for n in robots
        for a in ALGOS
        for q in Q_FUNCTIONS
    ]
    jobs += [
        job("table_long", long_steps, f"algo={a}", f"robots={n}", paper)
        for n in robots
        for a in ALGOS
    ]
    jobs += [
        job(
            "absolute_long",
            long_steps,
            "algo=iql",
            "q=mlp",
            f"robots={n}",
            "env.observation=absolute",
            paper,
        )
        for n in robots
    ]
    for a in ALGOS:
        for q in Q_FUNCTIONS:
            beta = ("algo.beta=null",) if q == "mlp" else ()  # hysteresis is a tabular step size
            jobs.append(
                job("box", box_steps, "env=box_pushing", f"algo={a}", f"q={q}", "robots=2", *beta)
            )
    return jobs


def run_job(job: Job, runs_dir: str) -> str:
    """Trains one configuration (its R runs in one process) as ``python train.py`` would."""
    from dcm_torchrl.compose import compose_config
    from dcm_torchrl.trainer import Trainer

    torch.set_num_threads(1)  # processes run in parallel; one thread each
    composed = compose_config(list(job.overrides))
    run_dir = Path(runs_dir, job.experiment, *composed.run_dir.parts[1:])
    Trainer(composed.config).train(run_dir, env_label=composed.env_label)
    return str(run_dir)


# ---------------------------------------------------------------------------- report
def _key(summary: dict) -> tuple:
    c = summary["config"]
    return (
        c["env"]["name"],
        c["env"].get("observation", "-"),
        c["robots"],
        c["algo"]["name"],
        c["q"]["name"],
    )


def _groups(runs_dir: Path, experiment: str) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = {}
    for s in find_summaries([runs_dir / experiment]):
        groups.setdefault(_key(s), []).append(s)
    return groups


def _row(runs: list[dict]) -> dict:
    metric = runs[0]["success_metric"]
    greedy = [r["final"][f"eval/{metric}"] for r in runs]
    reference = [r["final"][f"eval/reference_{metric}"] for r in runs]
    percent = [100 * g / ref for g, ref in zip(greedy, reference, strict=True)]
    row = {
        "seeds": [r["seed"] for r in runs],
        "greedy": iqm_ci(greedy),
        "percent": iqm_ci(percent),
        "worst_percent": min(percent),
        "reference": sum(reference) / len(reference),
        "training": iqm_ci([r["final"][metric] for r in runs]),
        "steps": runs[0]["total_steps"],
        "wall_s": runs[0]["wall_time_s"],  # the process that trained all R runs
    }
    if "eval/steps_to_finish_over_shortest" in runs[0]["final"]:
        row["over_shortest"] = iqm_ci(
            [r["final"]["eval/steps_to_finish_over_shortest"] for r in runs]
        )
    return row


def _table(groups: dict[tuple, list[dict]], reference_name: str) -> tuple[str, list[dict]]:
    header = (
        f"| obs | robots | algo | q | greedy (IQM [95 % CI]) | % of {reference_name} | worst seed "
        "| training rate | steps | wall s (all seeds) | steps to finish / shortest |\n"
        + "|---" * 11
        + "|\n"
    )
    lines, rows = [], []
    for key in sorted(groups):
        _, observation, n, algo, q = key
        row = _row(groups[key])
        rows.append({"key": list(key), **row})
        lines.append(
            f"| {observation} | {n} | {algo} | {q} | {format_ci(row['greedy'])} | "
            f"{format_ci(row['percent'], 0)} | {row['worst_percent']:.0f} % | {format_ci(row['training'])} "
            f"| {row['steps']} | {row['wall_s']:.0f} | "
            f"{format_ci(row['over_shortest'], 2) if 'over_shortest' in row else '-'} |"
        )
    return header + "\n".join(lines) + "\n", rows


def _curves_figure(groups: dict[tuple, list[dict]], path: Path, robots) -> Path:
    observations = ("relative", "absolute")
    fig, axes = new_figure(
        len(observations), len(robots), figsize=(4 * len(robots), 6.5), squeeze=False
    )
    styles = {"table": "--", "mlp": "-"}
    colors = {"dcm": "tab:blue", "iql": "tab:orange", "vdn": "tab:green"}
    for i, observation in enumerate(observations):
        for j, n in enumerate(robots):
            ax = axes[i][j]
            for (_, obs, m, algo, q), runs in sorted(groups.items()):
                if obs != observation or m != n:
                    continue
                metric = runs[0]["success_metric"]
                steps = runs[0]["eval_history"]["step"]
                percent = torch.tensor(
                    [
                        [
                            100 * g / max(r["final"][f"eval/reference_{metric}"], 1e-9)
                            for g in r["eval_history"][metric]
                        ]
                        for r in runs
                    ]
                )  # [seeds, evaluations]
                ax.plot(
                    steps,
                    percent.mean(0),
                    styles[q],
                    color=colors[algo],
                    label=f"{algo}, q={q}",
                )
            ax.axhline(95, color="grey", linewidth=0.8, linestyle=":")
            ax.set_title(f"{observation}, {n} robots", fontsize=9)
            ax.set_ylim(0, 115)
            ax.set_xlabel("joint steps")
            if j == 0:
                ax.set_ylabel("greedy captures, % of the chaser")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, path)


def write_report(runs_dir: Path, out: Path, command: str, robots) -> Path:
    figures = out / "figures" / "neural"
    sections, data = [], {}
    process_seconds = 0.0
    for experiment, reference in (
        ("moving", "chaser"),
        ("table_long", "chaser"),
        ("absolute_long", "chaser"),
        ("box", "BFS policy"),
    ):
        groups = _groups(runs_dir, experiment)
        if not groups:
            continue
        table, rows = _table(groups, reference)
        process_seconds += sum(runs[0]["wall_time_s"] for runs in groups.values())
        data[experiment] = rows
        sections.append(f"### {experiment}\n\n{table}")
        if experiment == "moving":
            figure = _curves_figure(groups, figures / "greedy_curves.png", robots)
            sections.append(f"![greedy curves]({figure.relative_to(out).as_posix()})\n")
    text = (
        "# Neural study: measured numbers\n\n"
        f"Generated by `{command}` from the run directories under `{shown_path(runs_dir, ROOT)}/`, which "
        "`python scripts/neural_study.py` trains (one thread per training process; training "
        f"took {process_seconds / 60:.0f} process-minutes in all); read in docs/neural.md. Greedy: captures (tasks) per 1000 steps of the "
        "saved policy, played greedily on a fresh evaluation env at the end of training; "
        "% of the reference: per seed, against the hand-coded chaser (BFS policy) on the same "
        "evaluation env; training rate: the success rate of the exploring policy over the "
        "last 10 % of training.\n\n" + "\n".join(sections)
    )
    path = out / "neural_study.md"
    write_text(path, text)
    write_text(out / "figures" / "neural" / "neural_study.json", json.dumps(data, indent=1))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="tiny runs: check the pipeline")
    parser.add_argument("--seeds", type=int, default=None, help="runs per configuration (5)")
    parser.add_argument("--steps", type=int, default=None, help="moving-target steps (5000)")
    parser.add_argument("--box-steps", type=int, default=None, help="box-task steps (10000)")
    parser.add_argument("--jobs", type=int, default=2, help="training processes in parallel")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "neural_study")
    parser.add_argument("--out", type=Path, default=None, help="report directory (docs/)")
    parser.add_argument(
        "--report-only", action="store_true", help="write the report from existing runs"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        help="train only the configurations with all these overrides (e.g. q=mlp); the report "
        "still reads every run directory under --runs",
    )
    args = parser.parse_args(argv)

    quick = args.quick
    seeds = args.seeds or (2 if quick else 5)
    steps = args.steps or (100 if quick else 5000)
    box_steps = args.box_steps or (100 if quick else 10_000)
    long_steps = 200 if quick else 20_000
    out = report_dir(args.out, args.runs, quick, tracked=ROOT / "docs")
    runs_dir = args.runs / ("quick" if quick else "full")
    jobs = make_jobs(quick, seeds, steps, box_steps, long_steps)
    if quick:  # one configuration per experiment and Q function is enough to test the pipeline
        jobs = [j for j in jobs if "algo=dcm" in j.overrides or j.experiment == "absolute_long"]
    if args.only:
        jobs = [j for j in jobs if set(args.only) <= set(j.overrides)]
    if not args.report_only:
        print(f"{len(jobs)} configurations x {seeds} seeds, {args.jobs} at a time", flush=True)
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            runs = pool.map(run_job, jobs, [str(runs_dir)] * len(jobs))
            for k, run_dir in enumerate(runs, 1):
                print(f"[{k}/{len(jobs)}] {run_dir}", flush=True)
    command = "python scripts/neural_study.py" + (" --quick" if quick else "")
    for flag, value in (("--seeds", args.seeds), ("--steps", args.steps)):
        command += f" {flag} {value}" if value else ""
    command += " --report-only" if args.report_only else ""
    robots = (2,) if quick else (2, 4, 8)
    path = write_report(runs_dir, out, command, robots)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
