"""A real (tiny) parallel Hydra multirun (joblib launcher), then scripts/compare.py on it."""

from __future__ import annotations

import json

import pytest
import torch
from helpers import load_script

from dcm_torchrl.stats import (
    final_value,
    fisher_exact,
    iqm,
    stratified_bootstrap_ci,
    trimmed_mean,
)


def test_multirun_then_compare(tmp_path, train_py, capsys):
    sweep = tmp_path / "sweep"
    train_py(
        "-m",
        "algo=dcm,iql",
        "robots=1,2",
        "seed=0,1",
        "num_envs=2",
        "total_steps=100",
        "log_interval=50",
        "eval_interval=0",
        "progress=false",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
    )
    summaries = sorted(sweep.rglob("summary.json"))
    assert len(summaries) == 8
    assert (
        sweep
        / "moving_target/robots_2/iql/eval_interval=0,log_interval=50,num_envs=2,total_steps=100/seed_1/summary.json"
    ).exists()
    capsys.readouterr()
    assert load_script("compare").main([str(sweep), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert (
        "| moving_target | 2 | iql[eval_interval=0,log_interval=50,num_envs=2,total_steps=100] | 2 |"
        in out
    )
    rows = json.loads((tmp_path / "cmp" / "table.json").read_text())
    assert len(rows) == 4 and all(r["seeds"] == 2 for r in rows)
    # Each row's mean is the mean over its seeds of each run's final value.
    for row in rows:
        finals = [
            final_value(s["history"][s["success_metric"]])
            for s in map(json.loads, (p.read_text() for p in summaries))
            if (s["robots"], s["label"]) == (row["robots"], row["label"])
        ]
        assert len(finals) == 2 and row["mean"] == pytest.approx(sum(finals) / 2)
    png = (tmp_path / "cmp" / "curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_iqm_matches_scipy_convention():
    x = torch.tensor([1.0, 2.0, 3.0, 4.0, 100.0, 6.0, 7.0, 8.0])
    # 8 values: cut int(0.25 * 8) = 2 from each end -> mean(3, 4, 6, 7) = 5
    assert iqm(x).item() == pytest.approx(5.0)
    assert trimmed_mean(torch.tensor([1.0, 2.0, 30.0]), 0.25).item() == pytest.approx(11.0)  # cut 0


def test_stratified_bootstrap_resamples_within_tasks():
    # Two tasks with constant scores: every replicate keeps one value from each task -> no spread.
    scores = torch.tensor([[1.0, 1.0, 1.0, 1.0], [5.0, 5.0, 5.0, 5.0]])
    point, low, high = stratified_bootstrap_ci(scores, statistic=lambda s: s.mean(-1))
    assert point == low == high == pytest.approx(3.0)
    point, low, high = stratified_bootstrap_ci(torch.arange(20.0), reps=4000)
    assert low < point < high and point == pytest.approx(iqm(torch.arange(20.0)).item())


def _summary(seed: int, curve: list, diverged_at=None) -> dict:
    return {
        "env": "moving_target",
        "robots": 2,
        "algo": "dcm",
        "label": "dcm",
        "seed": seed,
        "completed": True,
        "diverged_at": diverged_at,
        "success_metric": "captures_per_1000_steps",
        "history": {"step": [100, 200, 300], "captures_per_1000_steps": curve},
    }


def test_compare_counts_each_run_once_and_skips_what_it_cannot_use(tmp_path, capsys):
    """Issue 12, item 6: overlapping paths count a run once; an empty or broken summary.json is
    named and skipped, the report goes on; a diverged (NaN) run is counted apart, not averaged,
    and so is one stopped where it diverged (on_divergence=stop: not completed)."""
    sweep = tmp_path / "sweep"
    for seed in range(3):
        run = sweep / "moving_target" / "robots_2" / "dcm" / f"seed_{seed}"
        run.mkdir(parents=True)
        (run / "summary.json").write_text(json.dumps(_summary(seed, [1.0, 2.0, 3.0 + seed])))
    diverged = sweep / "moving_target" / "robots_2" / "dcm" / "seed_3"
    diverged.mkdir()
    (diverged / "summary.json").write_text(json.dumps(_summary(3, [1.0, None, None], 150)))
    stopped = sweep / "moving_target" / "robots_2" / "dcm" / "seed_4"  # on_divergence=stop
    stopped.mkdir()
    summary = _summary(4, [1.0], 100) | {"completed": False, "interrupted": False}
    summary["history"]["step"] = [100]  # stopped at its divergence: a shorter curve
    (stopped / "summary.json").write_text(json.dumps(summary))
    (sweep / "empty").mkdir()
    (sweep / "empty" / "summary.json").write_text("")
    (sweep / "foreign").mkdir()
    (sweep / "foreign" / "summary.json").write_text('{"hello": 1}')
    capsys.readouterr()
    paths = [str(sweep), str(sweep / "moving_target"), "--out", str(tmp_path / "cmp")]
    assert load_script("compare").main(paths) == 0
    captured = capsys.readouterr()
    assert "| moving_target | 2 | dcm | 3 (+2 diverged) |" in captured.out
    assert f"skipping {sweep / 'empty' / 'summary.json'}" in captured.err
    assert f"skipping {sweep / 'foreign' / 'summary.json'}: not a run summary" in captured.err
    (row,) = json.loads((tmp_path / "cmp" / "table.json").read_text())
    assert (row["seeds"], row["diverged"]) == (3, 2)
    assert row["mean"] == pytest.approx(sum(final_value([1.0, 2.0, 3.0 + s]) for s in range(3)) / 3)


def test_an_aggregate_has_its_own_directory_and_is_not_counted_as_a_seed(
    tmp_path, train_py, capsys
):
    """Issue 12, item 5: ``runs=2 log_runs=aggregate`` writes ``aggregate_seeds_0-1``, not into
    ``seed_0`` (a seed's own run stays), and compare.py leaves it out with a warning."""
    common = ["robots=2", "num_envs=2", "total_steps=40", "log_interval=20", "eval_interval=0"]
    train_py(*common, "progress=false", cwd=tmp_path)
    train_py(*common, "runs=2", "log_runs=aggregate", "progress=false", cwd=tmp_path)
    base = (
        tmp_path
        / "runs"
        / "moving_target"
        / "robots_2"
        / "dcm"
        / "eval_interval=0,log_interval=20,num_envs=2,total_steps=40"
    )
    assert sorted(p.name for p in base.iterdir()) == ["aggregate_seeds_0-1", "seed_0"]
    assert "run_seeds" not in json.loads((base / "seed_0" / "summary.json").read_text())
    aggregate = json.loads((base / "aggregate_seeds_0-1" / "summary.json").read_text())
    assert aggregate["run_seeds"] == [0, 1]
    capsys.readouterr()
    assert load_script("compare").main([str(tmp_path / "runs"), "--out", str(tmp_path / "c")]) == 0
    captured = capsys.readouterr()
    assert (
        "| moving_target | 2 | dcm[eval_interval=0,log_interval=20,num_envs=2,total_steps=40] | 1 |"
        in captured.out
    )
    assert "aggregate_seeds_0-1: an aggregate of 2 runs, not one seed" in captured.err


def test_the_table_reports_the_saved_policy_greedily_next_to_training(tmp_path, capsys):
    """Issue 13: compare's table shows, per row, the frozen tables played greedily at the end of
    each run (IQM and worst seed of eval/<success>_per_1000_steps) and their success rate."""
    from helpers import config

    from dcm_torchrl.trainer import Trainer

    finals = []
    for seed in (0, 1):
        trainer = Trainer(config("robots=2", "num_envs=2", "total_steps=100", "log_interval=50",
                                 "eval_interval=100", "eval_steps=50", f"seed={seed}"))  # fmt: skip
        finals.append(trainer.train(tmp_path / f"seed_{seed}")["final"])
    capsys.readouterr()
    assert load_script("compare").main([str(tmp_path), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "greedy at the end: IQM (worst seed) | greedy success rate |" in out
    (row,) = json.loads((tmp_path / "cmp" / "table.json").read_text())
    greedy = [f["eval/captures_per_1000_steps"] for f in finals]
    assert row["greedy_worst"] == min(greedy)
    assert row["greedy_iqm"] == pytest.approx(sum(greedy) / 2)  # IQM of two values: the mean
    rate = sum(f["eval/success_rate"] for f in finals) / 2
    assert row["greedy_success_rate"] == pytest.approx(rate)
    assert f"{row['greedy_iqm']:.1f} ({min(greedy):.1f}) | {rate:.3f} |" in out


def test_fisher_exact_two_sided_by_hand_and_as_scipy():
    """The two-sided p: the total probability of the tables (same margins) no more likely than
    the observed one."""
    # Fisher's tea taster, [[3, 1], [1, 3]]: top-left k has probability C(4,k) C(4,4-k) / 70, i.e.
    # 1, 16, 36, 16, 1 (/70); tables no more likely than k=3: k = 0, 1, 3, 4 -> 34/70.
    assert fisher_exact([[3, 1], [1, 3]]) == pytest.approx(34 / 70, rel=1e-12)
    assert fisher_exact([[5, 0], [0, 5]]) == pytest.approx(2 / 252, rel=1e-12)  # C(10,5) = 252
    # the tables as likely as the observed one count (k=2 and k=3 of [[2,3],[3,2]]): p = 1
    assert fisher_exact([[2, 3], [3, 2]]) == 1.0 and fisher_exact([[0, 0], [0, 0]]) == 1.0
    # scipy.stats.fisher_exact(table).pvalue (scipy 1.17.1), written down
    scipy_p = {
        ((10, 10), (1, 19)): 0.0033420517291485033,
        ((8, 2), (1, 5)): 0.034965034965034975,
        ((1, 9), (11, 3)): 0.0027594561852200836,
        ((7, 17), (15, 5)): 0.005768386750469949,
    }
    for table, p in scipy_p.items():
        assert fisher_exact(table) == pytest.approx(p, rel=1e-9)
        (a, b), (c, d) = table  # the test does not depend on which way round the table is
        assert fisher_exact([[d, c], [b, a]]) == pytest.approx(p, rel=1e-9)
        assert fisher_exact([[a, c], [b, d]]) == pytest.approx(p, rel=1e-9)
    with pytest.raises(ValueError, match="non-negative integer"):
        fisher_exact([[1, -1], [2, 3]])


def _box_summary(label: str, seed: int, greedy: float, ratio) -> dict:
    return {
        "env": "box_pushing",
        "robots": 4,
        "algo": label.split("[")[0],
        "label": label,
        "seed": seed,
        "completed": True,
        "success_metric": "tasks_per_1000_steps",
        "history": {"step": [100, 200], "tasks_per_1000_steps": [0.0, greedy]},
        "final": {
            "eval/tasks_per_1000_steps": greedy,
            "eval/success_rate": 1.0 if greedy > 0 else 0.0,
            "eval/steps_to_finish_over_shortest": ratio,
        },
    }


def test_compare_prints_the_seeds_and_fishers_test(tmp_path, capsys):
    """compare.py --per-seed --fisher A B: each seed's greedy result at the end, and how many
    seeds of A and of B finish tasks greedily, with Fisher's two-sided p."""
    outcomes = {"dcm": [40.0, 30.0, 0.0, 50.0], "iql": [0.0, 0.0, 0.0, 20.0]}
    ratios = {"dcm": [1.0, 1.5, None, 1.1], "iql": [None, None, None, 1.0]}
    for label in outcomes:
        for seed, (greedy, ratio) in enumerate(zip(outcomes[label], ratios[label], strict=True)):
            run = tmp_path / "box_pushing" / "robots_4" / label / f"seed_{seed + 5}"
            run.mkdir(parents=True)
            (run / "summary.json").write_text(
                json.dumps(_box_summary(label, seed + 5, greedy, ratio))
            )
    capsys.readouterr()
    argv = [str(tmp_path), "--out", str(tmp_path / "cmp"), "--per-seed", "--fisher", "dcm", "iql"]
    argv += ["--fisher", "iql", "dcm"]  # a second pair, the other way round
    assert load_script("compare").main(argv) == 0
    out = capsys.readouterr().out
    assert (
        "| box_pushing | 4 | dcm | 5-8 | 40.0, 30.0, 0.0, 50.0 | 1.00, 1.50, -, 1.10 | 2 of 4 |"
        in out
    )
    assert "| box_pushing | 4 | iql | 5-8 | 0.0, 0.0, 0.0, 20.0 | -, -, -, 1.00 | 1 of 4 |" in out
    p = fisher_exact([[3, 1], [1, 3]])
    assert (
        "box_pushing, 4 robots: seeds whose greedy policy finishes tasks at the end: dcm 3 of 4, "
        f"iql 1 of 4; Fisher exact test (two-sided) p = {p:.2g}" in out
    )
    assert f"iql 1 of 4, dcm 3 of 4; Fisher exact test (two-sided) p = {p:.2g}" in out
    assert load_script("compare").main([str(tmp_path), "--fisher", "dcm", "vdn"]) == 1


def test_per_seed_says_n_a_where_the_env_has_no_shortest_solution(tmp_path, capsys):
    """The moving target has no shortest solution: its ratio column is n/a, not '0 of N'."""
    summary = _box_summary("iql", 5, 90.0, None) | {"env": "moving_target", "robots": 8}
    summary["success_metric"] = "captures_per_1000_steps"
    summary["history"] = {"step": [100, 200], "captures_per_1000_steps": [80.0, 90.0]}
    summary["final"] = {"eval/captures_per_1000_steps": 90.0}
    run = tmp_path / "moving_target" / "robots_8" / "iql" / "seed_5"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps(summary))
    capsys.readouterr()
    assert load_script("compare").main([str(tmp_path), "--per-seed", "--out", str(tmp_path)]) == 0
    assert "| moving_target | 8 | iql | 5 | 90.0 | n/a | n/a |" in capsys.readouterr().out
