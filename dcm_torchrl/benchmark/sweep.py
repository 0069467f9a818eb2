"""The sweep case of ``scripts/bench.py --sweep``: a hyper-parameter grid as one batched run
(``grid.*``, :mod:`dcm_torchrl.grid`) against the same runs as one ``train.py`` process each.

The grid: ``grid.algo.alpha=[0.1,0.5,0.9] grid.algo.correlation=[uniform,identity,self]
runs=10`` on the moving target with 8 robots and one environment per run (the paper's learner),
``--sweep-steps`` joint steps each (100k), with ``train.py``'s defaults otherwise (greedy
evaluations included): 90 runs. Both sides are real ``python -m dcm_torchrl.train`` processes
timed end to end (start-up, training, evaluations, files). The sequential side runs
``--sweep-sample`` of the 90 jobs and extrapolates their mean wall time to 90; each process
reports its own peak resident memory.
"""

from __future__ import annotations

import itertools
import re
import subprocess
import sys
import time
from pathlib import Path

ALPHAS = ("0.1", "0.5", "0.9")
CORRELATIONS = ("uniform", "identity", "self")
SEEDS = 10
#: Runs the training module and reports the process's peak RSS on stderr at exit.
_WRAPPER = (
    "import atexit, resource, runpy, sys\n"
    "atexit.register(lambda: print('peak_rss_kb=%d' % "
    "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr))\n"
    "sys.argv = ['train.py', *sys.argv[1:]]\n"
    "runpy.run_module('dcm_torchrl.train', run_name='__main__')\n"
)


def common_overrides(steps: int, extra: tuple[str, ...] = ()) -> list[str]:
    """What both sides run with: train.py's defaults but these, and ``extra`` (e.g.
    ``eval_interval=0``: no greedy evaluations)."""
    fixed = ["env=moving_target", "robots=8", "num_envs=1", f"total_steps={steps}"]
    return [*fixed, "progress=false", *extra]


def grid_overrides(steps: int, extra: tuple[str, ...] = ()) -> list[str]:
    return [
        *common_overrides(steps, extra),
        f"grid.algo.alpha=[{','.join(ALPHAS)}]",
        f"grid.algo.correlation=[{','.join(CORRELATIONS)}]",
        f"runs={SEEDS}",
    ]


def sequential_jobs(steps: int, extra: tuple[str, ...] = ()) -> list[list[str]]:
    """The 90 single-run command lines, in grid order (point-major, then seeds)."""
    return [
        [*common_overrides(steps, extra), f"algo.alpha={a}", f"algo.correlation={c}", f"seed={s}"]
        for a, c in itertools.product(ALPHAS, CORRELATIONS)
        for s in range(SEEDS)
    ]


def timed_train(overrides: list[str], cwd: Path) -> dict:
    """One ``train.py`` process: its wall time and peak RSS (MB)."""
    cwd.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", _WRAPPER, *overrides], cwd=cwd, capture_output=True, text=True
    )
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"train.py {' '.join(overrides)} failed:\n{done.stderr[-2000:]}")
    peak = re.findall(r"peak_rss_kb=(\d+)", done.stderr)
    return {"wall_s": wall, "peak_rss_mb": int(peak[-1]) / 1024 if peak else None}


def bench_sweep(steps: int, sample: int, out: Path, extra: tuple[str, ...] = ()) -> dict:
    """The grid as one process and ``sample`` of its jobs one process each, extrapolated."""
    jobs = sequential_jobs(steps, extra)
    picked = [jobs[round(i * (len(jobs) - 1) / max(sample - 1, 1))] for i in range(sample)]
    print(f"  sweep: {sample} of the {len(jobs)} jobs, one process each ...", flush=True)
    sequential = [timed_train(job, out / "sequential") for job in picked]
    print(f"  sweep: the {len(jobs)} runs as one batched process ...", flush=True)
    grid = timed_train(grid_overrides(steps, extra), out / "grid")
    per_job = sum(s["wall_s"] for s in sequential) / len(sequential)
    estimate = per_job * len(jobs)
    result = {
        "steps": steps,
        "runs": len(jobs),
        "extra": list(extra),
        "grid_command": "python train.py " + " ".join(grid_overrides(steps, extra)),
        "grid_wall_s": grid["wall_s"],
        "grid_peak_rss_mb": grid["peak_rss_mb"],
        "sequential_sample": [" ".join(j) for j in picked],
        "sequential_wall_s": [s["wall_s"] for s in sequential],
        "sequential_peak_rss_mb": max((s["peak_rss_mb"] or 0) for s in sequential),
        "sequential_estimate_s": estimate,
        "speedup": estimate / grid["wall_s"],
    }
    print(
        f"  sweep: grid {grid['wall_s']:.1f} s, sequential {per_job:.1f} s a job x {len(jobs)} "
        f"= {estimate:.0f} s (estimated): {result['speedup']:.1f}x",
        flush=True,
    )
    return result


def sweep_table(sweep: dict) -> list[str]:
    """The report's lines for the sweep case."""
    minutes = sweep["sequential_estimate_s"] / 60
    return [
        "### A sweep as one batched run (moving target, 8 robots, one env a run)",
        "",
        f"`{sweep['grid_command']}` ({sweep['runs']} runs of {sweep['steps']} steps) against "
        f"the same runs as one `train.py` process each ({len(sweep['sequential_wall_s'])} "
        "measured, the mean extrapolated).",
        "",
        "| | wall time | peak RSS |",
        "|---|---:|---:|",
        f"| grid, one process | {sweep['grid_wall_s']:.1f} s | {sweep['grid_peak_rss_mb']:.0f} MB |",
        f"| sequential, one process a run | {sweep['sequential_estimate_s']:.0f} s "
        f"({minutes:.0f} min, estimated) | {sweep['sequential_peak_rss_mb']:.0f} MB each |",
        f"| sequential / grid | **{sweep['speedup']:.1f}x** | |",
        "",
    ]
