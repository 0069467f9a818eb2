"""scripts/reproduce_paper.py: the plan of ``--quick``, then every experiment, figure and the
report end to end on shorter runs, in this process (the runs in the script's pool of two)."""

from __future__ import annotations

import json
import re
from collections import Counter, defaultdict
from pathlib import Path

import torch
from helpers import load_script

from dcm_torchrl.compose import compose_config
from dcm_torchrl.stats import final_value

rp = load_script("reproduce_paper")
PNG = b"\x89PNG\r\n\x1a\n"


def test_the_quick_and_the_full_plan():
    plan = rp.make_plan(quick=True, seeds=None, extra=["algo.gamma=0.8"])
    assert (plan.seeds, plan.moving_steps, plan.box_steps, plan.robots) == (2, 600, 600, (2, 4, 8))
    # One job per curve: its seeds train as runs=<seeds> in one process.
    assert Counter(job.experiment for job in plan.jobs) == {
        "fig7": 4 * 3,  # (3 learners + the chaser) x robot counts
        "fig7_default": 3,  # the annealing DCM default x robot counts
        "box_paper": 4,  # 3 learners + BFS
        "box_tuned": 3,  # 3 learners
    }
    assert len(set(plan.jobs)) == len(plan.jobs) == 22
    for job in plan.jobs:
        o = dict(item.split("=", 1) for item in job.overrides)
        assert job.overrides[-1] == "algo.gamma=0.8"  # the command line's overrides come last
        assert o["progress"] == "false" and o["total_steps"] == "600"
        assert o["eval_interval"] == "120"  # five greedy evaluations, the last at the end
        # held-out seeds: 0-4 tuned the defaults
        assert o["algo"] in (*rp.ALGOS, "reference") and (o["runs"], o["seed"]) == ("2", "5")
        if job.experiment.startswith("fig7"):
            assert o["env"] == "moving_target" and o["num_envs"] == "1"
            assert o["robots"] in ("2", "4", "8")
            # the paper's settings, and the moving target's annealing DCM default beside them
            paper = o["algo"] != "reference" and job.experiment == "fig7"
            assert o.get("preset") == ("paper" if paper else None)
            assert job.experiment == "fig7" or o["algo"] == "dcm"
        else:
            assert o["env"] == "box_pushing" and o["robots"] == "2" and "num_envs" not in o
            paper = job.experiment == "box_paper" and o["algo"] != "reference"
            assert o.get("preset") == ("paper" if paper else None)
            assert job.experiment == "box_paper" or o["algo"] != "reference"
    full = rp.make_plan(quick=False, seeds=None, extra=[])
    assert (full.seeds, full.moving_steps, full.box_steps, len(full.jobs)) == (
        3,
        100_000,
        30_000,
        22,
    )
    assert rp.make_plan(quick=True, seeds=1, extra=[], steps=200).moving_steps == 200


def _summaries(runs: Path) -> dict[tuple, list[dict]]:
    """Every run's summary.json, by (experiment, robots, algo), in seed order."""
    found = defaultdict(list)
    for path in sorted(runs.rglob("summary.json")):
        s = json.loads(path.read_text())
        experiment = path.relative_to(runs).parts[0]
        found[experiment, s["robots"], s["algo"]].append(s)
    return {k: sorted(v, key=lambda s: s["seed"]) for k, v in found.items()}


def _final(runs: list[dict]) -> float:
    """The mean over seeds of each run's final value (the last 20 % of its success curve)."""
    finals = [final_value(s["history"][s["success_metric"]], rp.TAIL_FRACTION) for s in runs]
    return sum(finals) / len(finals)


def _curves(runs: list[dict], key: str, dtype=torch.float32) -> torch.Tensor:
    """``[seeds, windows]``; a window without data (null) is NaN."""
    rows = [[float("nan") if v is None else v for v in r["history"][key]] for r in runs]
    return torch.tensor(rows, dtype=dtype)


def test_a_quick_reproduction_never_writes_the_tracked_report(tmp_path):
    from dcm_torchrl.io import report_dir

    docs = rp.ROOT / "docs"
    assert report_dir(None, tmp_path, quick=True, tracked=docs) == tmp_path / "quick_report"
    assert report_dir(None, tmp_path, quick=False, tracked=docs) == docs
    assert report_dir(tmp_path / "x", tmp_path, quick=True, tracked=docs) == tmp_path / "x"


def test_reproduction_end_to_end(tmp_path, capsys):
    out, runs = tmp_path / "docs", tmp_path / "runs"
    # Short greedy evaluations (eval_steps=50) and short episodes (an evaluation plays the
    # episodes it started to their end): the pipeline is tested, not the numbers.
    extra = ["log_interval=20", "eval_steps=50", "env.max_steps=50"]
    argv = ["--quick", "--steps", "200", "--out", str(out), "--runs", str(runs), *extra]
    assert rp.main(argv) == 0
    for name in ("fig2_fig3_dq.png", "fig4_tasks.png", "fig7_captures.png"):
        png = (out / "figures" / "reproduction" / name).read_bytes()
        assert png[:8] == PNG and len(png) > 10_000, name

    # Every job of the plan trained, into train.py's layout below <runs>/quick/<experiment>/:
    # the directories the script printed, in plan order, checked against a composition of the
    # job's overrides for the first job of each experiment (a composition takes about 0.5 s).
    plan = rp.make_plan(quick=True, seeds=None, extra=extra, steps=200)
    printed = re.findall(r"^\[\d+/22\] (.+)$", capsys.readouterr().out, re.MULTILINE)
    assert len(printed) == len(set(printed)) == len(plan.jobs)
    composed = set()
    for job, first in zip(plan.jobs, map(Path, printed), strict=True):
        assert first.is_relative_to(runs / "quick" / job.experiment), (job, first)
        if job.experiment not in composed:
            composed.add(job.experiment)
            layout = compose_config(job.overrides).run_dir.parts[1:]
            assert first == Path(runs, "quick", job.experiment, *layout), job
        for seed in (5, 6):  # runs=2 lays its runs out as the seeds' own directories
            summary = json.loads((first.parent / f"seed_{seed}" / "summary.json").read_text())
            assert summary["completed"] and summary["steps"] == 200 and summary["seed"] == seed
            assert summary["history"]["step"] == list(range(20, 201, 20))  # 10 windows
            assert summary["eval_history"]["step"] == [40, 80, 120, 160, 200]
    assert len(list(runs.rglob("summary.json"))) == 2 * len(plan.jobs) == 44

    # The report states what the summaries say.
    report = (out / "reproduction.md").read_text()
    assert report.startswith("# Reproduction of the paper's experiments")
    command = "python scripts/reproduce_paper.py --quick --steps 200 " + " ".join(extra)
    assert f"`{command}`" in report
    assert "(2 seeds per curve, seeds 5-6, none of which tuned a default" in report
    assert "moving target 200 steps" in report and "22 jobs of 2 runs each in" in report
    assert "| paper says | measured here | agree? |" in report
    s = _summaries(runs / "quick")
    assert all(len(v) == 2 for v in s.values()) and len(s) == 12 + 3 + 4 + 3
    for n in (2, 4, 8):
        dcm, iql, chaser = (_final(s["fig7", n, a]) for a in ("dcm", "iql", "reference"))
        row = re.search(rf"\| Fig\. 7, {n} robots: captures low at first.*", report).group(0)
        assert f"final {dcm:.1f} per 1000 steps (chaser {chaser:.1f})" in row
        mean = _curves(s["fig7", n, "dcm"], "captures_per_1000_steps", torch.float64).mean(0)
        steps = s["fig7", n, "dcm"][0]["history"]["step"]
        half = next((t for t, v in zip(steps, mean.tolist(), strict=True) if v >= dcm / 2), None)
        assert f"half its final level at step {half}," in row
        k = max(2, len(mean) // 5)
        rising = (mean[-k:].mean() - mean[-2 * k : -k].mean()) / mean[-k:].mean().clamp_min(1e-9)
        assert f"the last 20 % of the run is {100 * rising.item():+.1f} % on the 20 % before" in row
        greedy = [r["final"]["eval/captures_per_1000_steps"] for r in s["fig7", n, "dcm"]]
        row = re.search(rf"\| \(implicit\) Fig\. 7, {n} robots: the learned tables.*", report)
        assert (
            f"played greedily at the end: {sum(greedy) / 2:.1f} per 1000 steps (worst seed "
            f"{min(greedy):.1f};" in row.group(0)
        )
        for label, experiment in (("dcm", "fig7"), ("dcm (default)", "fig7_default")):
            runs_ = s[experiment, n, "dcm"]
            percent = ", ".join(
                f"{100 * r['final']['eval/captures_per_1000_steps'] / r['final']['eval/reference_captures_per_1000_steps']:.0f}"
                for r in runs_
            )
            assert re.search(rf"\| {n} \| {re.escape(label)} \| .* \| {percent} \|", report)
        tail = mean[-max(2, len(mean) // 5) :]  # the last 20 %, at least two windows
        oscillation = (tail.std() / tail.mean().clamp_min(1e-9)).item()
        verdict = "yes" if oscillation < 0.1 else "no"
        assert (
            f"| Fig. 7, {n} robots: converged with small oscillations | relative std of the last "
            f"20 % of the mean curve: {oscillation:.2f} | {verdict} |"
        ) in report
        helps = "yes" if dcm > 1.02 * iql else "no"
        assert f"| final DCM {dcm:.1f} vs IQL {iql:.1f} | {helps} |" in report
    for fig, phase in ((2, "search"), (3, "push")):
        curves = _curves(s["box_paper", 2, "dcm"], f"{phase}/dq_abs_mean")
        first, last = curves[:, :2].nanmean().item(), curves[:, -2:].nanmean().item()
        row = re.search(rf"\| Fig\. {fig}: mean dQ of the {phase} phase.*", report).group(0)
        assert f"DCM mean abs dQ {first:.1f} in the first windows, {last:.1f} in the last" in row
    box = re.search(r"\| Fig\. 4 / text.*", report).group(0)
    paper, bfs = _final(s["box_paper", 2, "dcm"]), _final(s["box_paper", 2, "reference"])
    tuned = _final(s["box_tuned", 2, "dcm"])
    assert f"DCM finishes {paper:.1f} tasks per 1000 steps at the end (BFS {bfs:.1f})" in box
    assert f"with the tuned default {tuned:.1f} |" in box
    assert bfs > 0  # the BFS policy finishes tasks even in 200 steps: the column compares
