"""scripts/reproduce_paper.py --quick: every experiment, figure and the report, end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_reproduction_writes_figures_and_report(tmp_path):
    out, runs = tmp_path / "docs", tmp_path / "runs"
    subprocess.run(
        [
            sys.executable,
            "scripts/reproduce_paper.py",
            "--quick",
            "--out",
            str(out),
            "--runs",
            str(runs),
        ],
        cwd=ROOT,
        check=True,
        timeout=900,
        capture_output=True,
    )
    for name in ("fig2_fig3_dq.png", "fig4_tasks.png", "fig7_captures.png"):
        png = (out / "figures" / "reproduction" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, name
    report = (out / "reproduction.md").read_text()
    assert "| paper says | measured here | agree? |" in report
    assert "Fig. 7, 8 robots" in report and "Fig. 3: mean dQ of the push phase" in report
    assert len(list(runs.rglob("summary.json"))) == 38
