"""scripts/neural_study.py (docs/neural.md's numbers): the full plan, and ``--quick`` end to end."""

from __future__ import annotations

import json
from collections import Counter

from helpers import load_script

ns = load_script("neural_study")
PNG = b"\x89PNG\r\n\x1a\n"


def test_the_full_plan_covers_what_docs_neural_reports():
    jobs = ns.make_jobs(quick=False, seeds=5, steps=5000, box_steps=10000, long_steps=20000)
    assert Counter(j.experiment for j in jobs) == {
        "moving": 2 * 3 * 3 * 2,  # observations x robot counts x algorithms x Q functions
        "table_long": 3 * 3,
        "absolute_long": 3,  # q=mlp IQL, robot counts
        "box": 3 * 2,
    }
    assert len(set(jobs)) == len(jobs)
    for job in jobs:
        o = dict(item.split("=", 1) for item in job.overrides)
        assert o["runs"] == "5" and o["seed"] == str(ns.FIRST_SEED)  # held-out seeds 5-9
        if job.experiment == "moving":
            assert o["q"] in ("table", "mlp") and o["total_steps"] == "5000"
        if o.get("q") == "mlp" and o.get("env") == "box_pushing":
            assert o["algo.beta"] == "null"


def test_quick_study_writes_its_report(tmp_path):
    assert ns.main(["--quick", "--runs", str(tmp_path / "runs"), "--jobs", "1"]) == 0
    report = tmp_path / "runs" / "quick_report"
    text = (report / "neural_study.md").read_text()
    for section in ("### moving", "### table_long", "### absolute_long", "### box"):
        assert section in text
    assert "| relative | 2 | dcm | mlp |" in text and "| absolute | 2 | dcm | table |" in text
    assert (report / "figures" / "neural" / "greedy_curves.png").read_bytes()[:8] == PNG
    data = json.loads((report / "figures" / "neural" / "neural_study.json").read_text())
    assert {tuple(r["key"][3:]) for r in data["moving"]} == {("dcm", "mlp"), ("dcm", "table")}
    assert all(r["seeds"] == [5, 6] for rows in data.values() for r in rows)
    # --report-only rewrites the report from the same runs, training nothing
    assert ns.main(["--quick", "--report-only", "--runs", str(tmp_path / "runs")]) == 0
    assert "--report-only" in (report / "neural_study.md").read_text()
    assert json.loads((report / "figures" / "neural" / "neural_study.json").read_text()) == data
