"""Issue 15, beyond one machine: a sweep through Hydra's submitit launcher. ``submitit_local``
runs each job as its own process through the same submitit code path as ``submitit_slurm``
(only the executor differs), so the sweep's directories, and ``compare.py`` reading them, are
what a cluster run gives."""

from __future__ import annotations

import json
import subprocess
import sys

from helpers import ROOT, load_script

TINY = ["robots=2", "env.grid_size=5", "total_steps=300", "num_envs=4", "eval_interval=300",
        "eval_steps=100", "eval_envs=2", "progress=false"]  # fmt: skip


def test_a_sweep_through_the_submitit_launcher_is_read_by_compare(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    done = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "-m", "hydra/launcher=submitit_local",
         "algo=dcm,iql", *TINY, f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Submitit 'local' sweep output dir" in done.stdout + done.stderr
    summaries = sorted(sweep.glob("moving_target/robots_2/*/*/seed_0/summary.json"))
    assert [p.parts[-4] for p in summaries] == ["dcm", "iql"]  # the standard layout
    for path in summaries:
        summary = json.loads(path.read_text())
        assert summary["completed"] and summary["steps"] == 300
    capsys.readouterr()
    assert load_script("compare").main([str(sweep), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    assert "| moving_target | 2 | dcm" in out and "| moving_target | 2 | iql" in out
