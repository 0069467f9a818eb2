"""Is DCM-MultiQ's final table a good greedy policy? The measurements of docs/greedy_study.md
(issue 13).

    python scripts/greedy_study.py                  # the full study (about 30 min on 2 cores)
    python scripts/greedy_study.py --quick          # a smoke test of every step
    python scripts/greedy_study.py --report-only    # the report from the runs already trained
    python scripts/greedy_study.py --evaluate-only  # ... after their longer evaluation

With the paper's settings (alpha = gamma = 0.9, Boltzmann T = 1) DCM trains at the hand-coded
chaser's rate on the moving target, but on some seeds its saved table, played greedily, loops
until truncation. Every setting below is trained with ``runs=R`` in one process on the held-out
seeds 5, 6, ... (the settings were screened on seeds 0-4, the ``screen`` experiment) and
evaluated once, at the end, on ``eval_envs=32`` environments for ``eval_steps=1000`` joint
steps: greedily, with the frozen table sampled at the exploration's final temperature
(``eval/sample/``), and the chaser on the same evaluation env. Experiments:

- ``heldout``: every setting of :data:`SETTINGS` at train.py's batching (16 environments per
  run, 20000 steps) with 2, 4 and 8 robots;
- ``one_env``: the paper's batching (one environment per run, 100k steps) with 8 robots, for
  the baseline, the chosen setting and IQL, evaluated every 20k steps;
- ``screen`` (``--screen``): the same settings on the tuning seeds 0-4;
- a longer evaluation of the held-out tables of :data:`LONG_SETTINGS`: ``scripts/evaluate.py``
  plays each saved table greedily for :data:`LONG_EPISODES` episodes from fresh start states
  (the chaser on the same ones), because 32 x 1000 steps is about 3700 episodes with 2 robots,
  and a seed's % of the chaser then moves by about a point from one evaluation to the next.

The step-size decay and the temperature annealing run over the whole run (their steps are
``total_steps``), so a longer run keeps the same shape. Writes ``<out>/greedy_study.md`` and
``<out>/figures/greedy/*.png`` (+ the rows as JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # runs from a checkout that was not installed, too

from dcm_torchrl.figures import colormap, new_figure, save_figure  # noqa: E402
from dcm_torchrl.io import report_dir, shown_path, write_text  # noqa: E402
from dcm_torchrl.stats import format_ci, iqm_ci  # noqa: E402

TUNING_SEED, HELDOUT_SEED = 0, 5  # settings were chosen on seeds 0-4; 5-14 are held out
TARGET = 95.0  # greedy % of the chaser every seed must reach
EVALUATION = ("eval_envs=32", "eval_steps=1000")
METRIC = "captures_per_1000_steps"


@dataclass(frozen=True)
class Setting:
    name: str
    what: str
    overrides: Callable[[int], tuple[str, ...]]  # total_steps -> overrides


def _alpha(final: float, steps: int, start: int = 0) -> tuple[str, ...]:
    start_ = (f"algo.alpha_anneal_start={start}",) if start else ()
    return (f"algo.alpha_final={final}", f"algo.alpha_anneal_steps={steps}", *start_)


def _temperature(final: float, steps: int) -> tuple[str, ...]:
    return (f"algo.temperature_final={final}", f"algo.anneal_steps={steps}")


#: The grid, in the report's order. ``chosen`` is the recommended DCM default.
SETTINGS = (
    Setting("baseline", "DCM, the paper's settings (today's default)", lambda k: ()),
    Setting(
        "chosen",
        "DCM, alpha 0.9 -> 0.1 and T 1 -> 0.1 over the run",
        lambda k: (*_alpha(0.1, k), *_temperature(0.1, k)),
    ),
    Setting("alpha_0.1", "DCM, alpha 0.9 -> 0.1 over the run", lambda k: _alpha(0.1, k)),
    Setting(
        "alpha_0.1_last_half",
        "DCM, alpha 0.9 -> 0.1 over the last 50 %",
        lambda k: _alpha(0.1, k // 2, k - k // 2),
    ),
    Setting("alpha_0.01", "DCM, alpha 0.9 -> 0.01 over the run", lambda k: _alpha(0.01, k)),
    Setting("temperature_0.1", "DCM, T 1 -> 0.1 over the run", lambda k: _temperature(0.1, k)),
    Setting("excluded", "DCM, algo.waiting=excluded", lambda k: ("algo.waiting=excluded",)),
    Setting("iql", "IQL, the paper's settings (reference)", lambda k: ("algo=iql",)),
)
#: Also screened on seeds 0-4 (``--screen``), left out of the held-out grid.
SCREEN_ONLY = (
    Setting("alpha_0.05", "DCM, alpha 0.9 -> 0.05 over the run", lambda k: _alpha(0.05, k)),
    Setting(
        "alpha_0.1_last_quarter",
        "DCM, alpha 0.9 -> 0.1 over the last 25 %",
        lambda k: _alpha(0.1, k // 4, k - k // 4),
    ),
    Setting(
        "excluded+alpha_0.1",
        "DCM, algo.waiting=excluded, alpha 0.9 -> 0.1 over the run",
        lambda k: ("algo.waiting=excluded", *_alpha(0.1, k)),
    ),
)
ONE_ENV_SETTINGS = ("baseline", "chosen", "iql")
LONG_SETTINGS = ("baseline", "chosen", "iql")
LONG_EPISODES = 20_000  # per seed; the quick study plays 200
LONG_FILE = "long_evaluation.json"  # in <runs>/heldout/<setting>/robots_<n>/
BY_NAME = {s.name: s for s in SETTINGS + SCREEN_ONLY}


@dataclass(frozen=True)
class Job:
    experiment: str
    setting: str
    robots: int
    overrides: tuple[str, ...]

    @property
    def path(self) -> Path:
        return Path(self.experiment, self.setting, f"robots_{self.robots}")


def make_jobs(quick: bool, seeds: int, screen: bool) -> list[Job]:
    robots = (2,) if quick else (2, 4, 8)
    steps = 300 if quick else 20_000
    one_env_steps = 500 if quick else 100_000

    def job(experiment, setting, n, length, first_seed, *extra, runs=seeds):
        overrides = (
            *BY_NAME[setting].overrides(length),
            "env=moving_target",
            f"robots={n}",
            f"total_steps={length}",
            f"runs={runs}",
            f"seed={first_seed}",
            "progress=false",
            *EVALUATION,
            *extra,
        )
        return Job(experiment, setting, n, overrides)

    jobs = [
        job("heldout", s.name, n, steps, HELDOUT_SEED, f"eval_interval={steps}")
        for n in robots
        for s in SETTINGS
    ]
    jobs += [
        job(
            "one_env",
            name,
            robots[-1],
            one_env_steps,
            HELDOUT_SEED,
            "num_envs=1",
            f"eval_interval={one_env_steps // 5}",
        )
        for name in ONE_ENV_SETTINGS
    ]
    if screen:  # the tuning seeds 0-4, whatever ``seeds`` says
        jobs += [
            job(
                "screen",
                s.name,
                n,
                steps,
                TUNING_SEED,
                f"eval_interval={steps}",
                runs=2 if quick else HELDOUT_SEED - TUNING_SEED,
            )
            for n in robots
            for s in SETTINGS + SCREEN_ONLY
        ]
    return jobs


def run_job(job: Job, runs_dir: str) -> tuple[str, float]:
    """Trains one setting (its R runs in one process) as ``python train.py`` would."""
    from dcm_torchrl.compose import compose_config
    from dcm_torchrl.trainer import Trainer

    torch.set_num_threads(1)  # one core per training process
    start = time.perf_counter()
    composed = compose_config(list(job.overrides))
    run_dir = Path(runs_dir) / job.path
    Trainer(composed.config).train(run_dir, env_label=composed.env_label)
    return str(run_dir), time.perf_counter() - start


def long_evaluations(runs_dir: Path, episodes: int) -> None:
    """``scripts/evaluate.py run=<setting's robots_n dir> episodes=<episodes>`` for each held-out
    setting of :data:`LONG_SETTINGS`, into ``<dir>/long_evaluation.json``."""
    import contextlib
    import io

    from dcm_torchrl.evaluate import parse_args
    from dcm_torchrl.evaluate import run as evaluate

    for name in LONG_SETTINGS:
        for directory in sorted((runs_dir / "heldout" / name).glob("robots_*")):
            options = parse_args(
                [f"run={directory}", f"episodes={episodes}", f"out={directory / LONG_FILE}"]
            )
            with contextlib.redirect_stdout(io.StringIO()):  # a table per seed; the report has it
                evaluate(options)
            print(f"evaluated {shown_path(directory, ROOT)}: {episodes} episodes per seed")


def _long_rows(runs_dir: Path) -> dict[int, dict[str, dict]]:
    """``{robots: {setting: {"percent": [per seed], "episodes": K}}}`` from the JSON files."""
    rows: dict[int, dict[str, dict]] = {}
    for name in LONG_SETTINGS:
        for path in sorted((runs_dir / "heldout" / name).glob(f"robots_*/{LONG_FILE}")):
            entries = sorted(json.loads(path.read_text())["runs"], key=lambda e: e["seed"])
            percent = [100 * e["ratio_to_reference"][METRIC] for e in entries]
            rows.setdefault(entries[0]["robots"], {})[name] = {
                "seeds": [e["seed"] for e in entries],
                "percent": percent,
                "episodes": entries[0]["learned"]["episodes"],
                "steps_per_episode": [e["learned"]["steps_per_episode"] for e in entries],
            }
    return rows


def _long_section(rows: dict[int, dict[str, dict]], runs_dir: Path) -> str:
    episodes = next(iter(next(iter(rows.values())).values()))["episodes"]
    where = shown_path(runs_dir / "heldout", ROOT)
    lines = [
        "## A longer evaluation of the held-out tables",
        "",
        f"The same saved tables, each played greedily for {episodes} episodes from fresh start "
        "states (seed 1000000, which no training uses), each episode to its end, and the chaser "
        "on the same start states: "
        f"`python scripts/evaluate.py run={where}/<setting>/robots_<n> episodes={episodes}`. "
        "The in-training evaluation above plays 32 x 1000 steps, about 3700 episodes with 2 "
        "robots, and a seed's % of the chaser moves by about a point between two such "
        "evaluations. Per seed, % of the chaser's captures per 1000 steps, lowest first:",
        "",
        "| robots | setting | worst seed | seeds >= 95 % | every seed, lowest first |",
        "|---:|---|---|---|---|",
    ]
    for n in sorted(rows):
        for name, row in rows[n].items():
            percent = sorted(row["percent"])
            at_target = sum(p >= TARGET for p in percent)
            lines.append(
                f"| {n} | {name} | {percent[0]:.1f} % | {at_target}/{len(percent)} | "
                + ", ".join(f"{p:.1f}" for p in percent)
                + " |"
            )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- report
def _summaries(directory: Path) -> list[dict]:
    runs = [json.loads(p.read_text()) for p in sorted(directory.glob("seed_*/summary.json"))]
    return sorted(runs, key=lambda r: r["seed"])


def _number(value) -> float:
    return float("nan") if value is None else float(value)  # summary.json writes NaN as null


def _percent(run: dict, prefix: str = "eval/") -> float:
    final = run["final"]
    return 100 * _number(final[f"{prefix}{METRIC}"]) / _number(final[f"eval/reference_{METRIC}"])


def _row(runs: list[dict]) -> dict:
    final = [r["final"] for r in runs]
    percent = [_percent(r) for r in runs]
    return {
        "seeds": [r["seed"] for r in runs],
        "training": iqm_ci([_number(f[METRIC]) for f in final]),
        "worst_training": min(_number(f[METRIC]) for f in final),
        "greedy": iqm_ci([_number(f[f"eval/{METRIC}"]) for f in final]),
        "reference": sum(_number(f[f"eval/reference_{METRIC}"]) for f in final) / len(final),
        "percent": iqm_ci(percent),
        "percent_by_seed": percent,
        "worst_percent": min(percent),
        "at_target": sum(p >= TARGET for p in percent),
        "success": iqm_ci([_number(f["eval/success_rate"]) for f in final]),
        "truncation": iqm_ci([_number(f["eval/truncation_rate"]) for f in final]),
        "sample_percent": iqm_ci([_percent(r, "eval/sample/") for r in runs]),
        "steps": runs[0]["total_steps"],
        "num_envs": runs[0]["num_envs"],
        "wall_s": runs[0]["wall_time_s"],  # the process that trained all R runs
    }


HEADER = (
    "| setting | training rate | worst seed (training) | greedy captures / 1000 | "
    "greedy % of chaser | worst seed | seeds >= 95 % | success rate % | truncation rate % "
    "| sampled % of chaser | wall s (all seeds) |\n" + "|---" * 11 + "|\n"
)


def _line(setting: str, row: dict) -> str:
    return (
        f"| {setting} | {format_ci(row['training'])} | {row['worst_training']:.1f} "
        f"| {format_ci(row['greedy'])} | {format_ci(row['percent'])} | {row['worst_percent']:.1f} % "
        f"| {row['at_target']}/{len(row['seeds'])} | {format_ci(row['success'], 1, 100)} "
        f"| {format_ci(row['truncation'], 1, 100)} | {format_ci(row['sample_percent'], 0)} "
        f"| {row['wall_s']:.0f} |"
    )


def _experiment(runs_dir: Path, experiment: str) -> dict[int, dict[str, dict]]:
    """``{robots: {setting: row}}`` for the settings trained under ``experiment``."""
    rows: dict[int, dict[str, dict]] = {}
    for name in BY_NAME:
        for directory in sorted((runs_dir / experiment / name).glob("robots_*")):
            runs = _summaries(directory)
            if runs:
                rows.setdefault(runs[0]["robots"], {})[name] = _row(runs) | {"runs": runs}
    return rows


def _tables(rows: dict[int, dict[str, dict]], title: str) -> str:
    out = []
    for n in sorted(rows):
        first = next(iter(rows[n].values()))
        seeds = first["seeds"]
        out.append(
            f"#### {title}: {n} robots ({first['num_envs']} env(s) per run, {first['steps']} "
            f"steps, seeds {seeds[0]}-{seeds[-1]})\n\n"
            + HEADER
            + "\n".join(_line(name, row) for name, row in rows[n].items())
            + "\n"
        )
    return "\n".join(out)


def _percent_figure(panels: list[tuple[str, dict[str, dict]]], path: Path) -> Path:
    """Greedy % of the chaser, one dot per seed, per setting; a panel per robot count."""
    fig, axes = new_figure(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    colors = colormap()
    for ax, (title, rows) in zip(axes[0], panels, strict=True):
        for k, row in enumerate(rows.values()):
            values = row["percent_by_seed"]
            jitter = torch.linspace(-0.15, 0.15, len(values)).tolist()
            ax.scatter([k + j for j in jitter], values, s=12, color=colors(k % 10))
            ax.hlines(row["percent"][0], k - 0.3, k + 0.3, color="black", linewidth=1)
        ax.axhline(TARGET, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xticks(range(len(rows)), list(rows), rotation=60, ha="right", fontsize=7)
        ax.set_ylim(0, 110)
        ax.set_title(title, fontsize=9)
    axes[0][0].set_ylabel("greedy, % of the chaser\n(dots: seeds, bar: IQM)")
    return save_figure(fig, path)


def _one_env_curves(rows: dict[str, dict], path: Path) -> Path:
    """Greedy % of the chaser along training with one environment per run (mean over seeds)."""
    fig, axes = new_figure(1, 1, figsize=(5.5, 4), squeeze=False)
    ax = axes[0][0]
    for k, (name, row) in enumerate(rows.items()):
        runs = row["runs"]
        steps = runs[0]["eval_history"]["step"]
        percent = torch.tensor(
            [
                [
                    100 * _number(g) / max(_number(r["final"][f"eval/reference_{METRIC}"]), 1e-9)
                    for g in r["eval_history"][METRIC]
                ]
                for r in runs
            ]
        )  # [seeds, evaluations]; against the final evaluation's chaser rate
        ax.plot(steps, percent.mean(0), "o-", color=colormap()(k % 10), label=name)
    ax.axhline(TARGET, color="grey", linewidth=0.8, linestyle=":")
    ax.set_ylim(0, 110)
    ax.set_xlabel("joint steps (one environment per run)")
    ax.set_ylabel("greedy captures, % of the chaser (mean of seeds)")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def _verdict(heldout: dict[int, dict[str, dict]]) -> str:
    lines = []
    for name in ("baseline", "chosen", "iql"):
        parts = []
        for n in sorted(heldout):
            row = heldout[n].get(name)
            if row is not None:
                parts.append(
                    f"{n} robots: worst seed {row['worst_percent']:.1f} % "
                    f"({row['at_target']}/{len(row['seeds'])} seeds >= {TARGET:.0f} %), "
                    f"training rate {row['training'][0]:.1f}"
                )
        if parts:
            lines.append(f"- **{name}**: " + "; ".join(parts) + ".")
    return "\n".join(lines)


def write_report(runs_dir: Path, out: Path, command: str) -> Path:
    figures = out / "figures" / "greedy"
    heldout = _experiment(runs_dir, "heldout")
    one_env = _experiment(runs_dir, "one_env")
    screen = _experiment(runs_dir, "screen")
    settings = "\n".join(
        f"| {s.name} | {s.what} | `{' '.join(s.overrides(20_000)) or '(none)'}` |"
        for s in SETTINGS + SCREEN_ONLY
    )
    sections = [
        "## The settings\n\n| name | what | overrides at 20000 steps |\n|---|---|---|\n"
        + settings
        + "\n\nThe step-size and temperature schedules are geometric and span the whole run "
        "(with one environment per run and 100k steps, their steps are 100000).\n"
    ]
    if heldout:
        sections.append("## Held-out seeds\n\n" + _verdict(heldout) + "\n")
        sections.append(_tables(heldout, "held out"))
    long_rows = _long_rows(runs_dir)
    if long_rows:
        sections.append(_long_section(long_rows, runs_dir))
    data: dict = {}
    panels = [(f"{n} robots, held-out seeds", heldout[n]) for n in sorted(heldout)]
    if one_env:
        sections.append(
            "## One environment per run (the paper's batching)\n\n" + _tables(one_env, "one env")
        )
        for n in sorted(one_env):
            panels.append((f"{n} robots, one env per run", one_env[n]))
            curves = _one_env_curves(one_env[n], figures / f"one_env_robots_{n}.png")
            sections.append(
                f"![one env per run, {n} robots]({curves.relative_to(out).as_posix()})\n"
            )
    if panels:
        figure = _percent_figure(panels, figures / "greedy_percent.png")
        sections.insert(
            2 if heldout else 1,
            f"![greedy % of the chaser per seed]({figure.relative_to(out).as_posix()})\n",
        )
    if screen:
        sections.append(
            "## Screening (tuning seeds 0-4)\n\nHow the setting was chosen; not held out "
            "(`--screen`; its wall times were measured on a machine shared with other work).\n\n"
            + _tables(screen, "screen")
        )
    process_seconds = 0.0
    for experiment, rows in (("heldout", heldout), ("one_env", one_env), ("screen", screen)):
        data[experiment] = {
            str(n): {name: {k: v for k, v in row.items() if k != "runs"} for name, row in r.items()}
            for n, r in rows.items()
        }
        process_seconds += sum(row["wall_s"] for r in rows.values() for row in r.values())
    data["long_evaluation"] = {str(n): r for n, r in long_rows.items()}
    text = (
        "# Greedy study: is DCM's final table a good greedy policy? (issue 13)\n\n"
        f"Generated by `{command}` from the run directories under `{shown_path(runs_dir, ROOT)}/`, "
        "which `python scripts/greedy_study.py` trains (one thread per training process; "
        f"training took {process_seconds / 60:.0f} process-minutes in all). Moving target, "
        "train.py's defaults unless a setting says otherwise (alpha = gamma = 0.9, Boltzmann "
        "T = 1, 16 environments per run, 20000 steps). Each table was evaluated at the end of "
        "training on 32 fresh environments for 1000 joint steps. **Training rate**: captures "
        "per 1000 steps of the exploring policy over the last 10 % of training "
        "(`final.captures_per_1000_steps`). **Greedy**: the saved table played greedily; "
        "**% of chaser**: per seed, against the hand-coded chaser on the same evaluation env "
        f"(target: >= {TARGET:.0f} % on every seed); **success rate**: episodes that end in a "
        "capture, **truncation rate**: episodes cut at `env.max_steps` (both of the greedy "
        "policy); **sampled**: the frozen table sampled at the exploration's final temperature. "
        "IQM over seeds with a 95 % stratified-bootstrap interval.\n\n" + "\n".join(sections)
    )
    path = out / "greedy_study.md"
    write_text(path, text)
    write_text(figures / "greedy_study.json", json.dumps(data, indent=1))
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="tiny runs: check the pipeline")
    parser.add_argument("--seeds", type=int, default=None, help="runs per setting (10)")
    parser.add_argument("--screen", action="store_true", help="also the tuning seeds 0-4")
    parser.add_argument("--jobs", type=int, default=1, help="training processes in parallel")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "greedy_study")
    parser.add_argument("--out", type=Path, default=None, help="report directory (docs/)")
    parser.add_argument(
        "--report-only", action="store_true", help="write the report from existing runs"
    )
    parser.add_argument(
        "--evaluate-only",
        action="store_true",
        help="the longer evaluation of the runs already trained, then the report",
    )
    parser.add_argument(
        "--only", nargs="+", default=None, help="train only these experiments or settings"
    )
    args = parser.parse_args(argv)

    quick = args.quick
    seeds = args.seeds or (2 if quick else 10)
    out = report_dir(args.out, args.runs, quick, tracked=ROOT / "docs")
    runs_dir = args.runs / ("quick" if quick else "full")
    jobs = make_jobs(quick, seeds, args.screen)
    if args.only:
        jobs = [j for j in jobs if {j.experiment, j.setting} & set(args.only)]
    if not (args.report_only or args.evaluate_only):
        print(f"{len(jobs)} jobs, {args.jobs} at a time", flush=True)
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            done = pool.map(run_job, jobs, [str(runs_dir)] * len(jobs))
            for k, (run_dir, seconds) in enumerate(done, 1):
                print(
                    f"[{k}/{len(jobs)}] {seconds:.0f} s {shown_path(Path(run_dir), ROOT)}",
                    flush=True,
                )
    if not args.report_only:
        long_evaluations(runs_dir, 200 if quick else LONG_EPISODES)
    command = "python scripts/greedy_study.py" + (" --quick" if quick else "")
    command += f" --seeds {args.seeds}" if args.seeds else ""
    command += " --report-only" if args.report_only else ""
    command += " --evaluate-only" if args.evaluate_only else ""
    path = write_report(runs_dir, out, command)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
