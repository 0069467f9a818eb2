"""Issue 15, beyond one machine: sweeps through Hydra's submitit and Ray launchers.

``submitit_local`` runs each job as its own process through the same submitit code path as
``submitit_slurm`` (only the executor differs); ``hydra/launcher=ray`` starts a local Ray
cluster and runs each job as a Ray task, as it would on a remote one. So the sweeps'
directories, and ``compare.py`` reading them, are what a cluster run gives.

The Ray launcher pins ``cloudpickle<3`` and pulls ``ray[default]``, so it is not in the
``dev`` extra: ``.ci/run`` installs the ``ray`` extra in a venv of its own and runs the Ray test
there with ``DCM_REQUIRE_RAY=1``, which turns the skip below (for a plain dev install) into a
failure.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest
from helpers import ROOT, load_script

TINY = ["robots=2", "env.grid_size=5", "total_steps=300", "num_envs=4", "eval_interval=300",
        "eval_steps=100", "eval_envs=2", "env.max_steps=50", "progress=false"]  # fmt: skip


def _multirun(sweep, *overrides: str) -> str:
    """``python train.py -m <overrides>`` of the tiny config into ``sweep``; its output."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "-m", *overrides, *TINY,
         f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout + done.stderr


def _completed_then_compared(summaries, sweep, tmp_path, capsys) -> str:
    """Every run finished its 300 steps; ``compare.py`` on the sweep, its printed table."""
    for path in summaries:
        summary = json.loads(path.read_text())
        assert summary["completed"] and summary["steps"] == 300
    capsys.readouterr()
    assert load_script("compare").main([str(sweep), "--out", str(tmp_path / "cmp")]) == 0
    return capsys.readouterr().out


def test_a_sweep_through_the_submitit_launcher_is_read_by_compare(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    output = _multirun(sweep, "hydra/launcher=submitit_local", "algo=dcm,iql")
    assert "Submitit 'local' sweep output dir" in output
    summaries = sorted(sweep.glob("moving_target/robots_2/*/*/seed_0/summary.json"))
    assert [p.parts[-4] for p in summaries] == ["dcm", "iql"]  # the standard layout
    out = _completed_then_compared(summaries, sweep, tmp_path, capsys)
    assert "| moving_target | 2 | dcm" in out and "| moving_target | 2 | iql" in out


def _ray_launcher_installed() -> bool:
    return importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is not None


@pytest.mark.skipif(
    not _ray_launcher_installed() and os.environ.get("DCM_REQUIRE_RAY") != "1",
    reason="hydra-ray-launcher is not installed (.ci/run runs this test in a venv with the "
    "ray extra)",
)
def test_grid_blocks_through_the_ray_launcher_are_read_by_compare(tmp_path, capsys):
    """One Ray job per block of grid points (configuration.md's recipe for a cluster): two jobs
    of a batched grid each, on a local Ray cluster; every (point, seed) lands in the standard
    layout as if it had been its own job, and ``compare.py`` reads them as three variants."""
    assert _ray_launcher_installed(), "DCM_REQUIRE_RAY=1 but hydra-ray-launcher is missing"
    sweep = tmp_path / "sweep"
    output = _multirun(sweep, "hydra/launcher=ray", "grid.algo.alpha=[0.5,0.9],[0.1]", "runs=2")
    assert "Ray Launcher is launching 2 jobs" in output
    summaries = sorted(sweep.glob("moving_target/robots_2/dcm/*/seed_*/summary.json"))
    points = sorted({p.parts[-3].split(",")[0] for p in summaries})
    assert points == ["algo.alpha=0.1", "algo.alpha=0.5", "algo.alpha=0.9"]
    assert len(summaries) == 6 and {p.parts[-2] for p in summaries} == {"seed_0", "seed_1"}
    out = _completed_then_compared(summaries, sweep, tmp_path, capsys)
    for point in points:
        assert point in out, out
