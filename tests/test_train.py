"""The real entry point: runs, files, TensorBoard events, learning, interruption.

``python train.py`` runs in this process (the ``train_py`` fixture: Hydra's own main on
``sys.argv``), except for Ctrl-C, which needs a process of its own to interrupt.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers import ROOT, config, registered

from dcm_torchrl.trainer import Trainer


def read_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_train_py_writes_a_complete_run(tmp_path, train_py):
    run_dir = tmp_path / "run"
    train_py(
        "robots=2",
        "num_envs=8",
        "total_steps=600",
        "log_interval=200",
        "eval_steps=50",
        "eval_envs=2",
        "progress=false",
        f"hydra.run.dir={run_dir}",
    )
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["completed"] and summary["steps"] == 600 and not summary["interrupted"]
    assert summary["history"]["step"] == [200, 400, 600]
    scalars = read_scalars(run_dir)
    for tag in [
        "train/captures_per_1000_steps",
        "train/episode_return",
        "train/episode_length",
        "train/dq_mean",
        "train/dq_abs_mean",
        "perf/steps_per_second",
        "train/robot_1/dq_abs_mean",
    ]:
        assert tag in scalars, tag
    assert [s for s, _ in scalars["train/captures_per_1000_steps"]] == [200, 400, 600]
    assert [s for s, _ in scalars["eval/captures_per_1000_steps"]] == [600]  # the final one
    table = torch.load(run_dir / "qtable.pt")["table"]
    assert table.shape == (2, 362, 4) and table.abs().sum() > 0
    assert table[:, 361].abs().sum() == 0  # frozen holders: the holding state is never updated
    assert "robots: 2" in (run_dir / "config.yaml").read_text()


def test_default_layout_and_overwrite(tmp_path, train_py, capsys):
    args = [
        "robots=1",
        "num_envs=2",
        "total_steps=50",
        "log_interval=25",
        "eval_interval=0",
        "progress=false",
        "seed=3",
    ]
    for _ in range(2):
        train_py(*args, cwd=tmp_path)
    run_dir = (
        tmp_path
        / "runs/moving_target/robots_1/dcm/eval_interval=0,log_interval=25,num_envs=2,total_steps=50/seed_3"
    )
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["label"] == "dcm[eval_interval=0,log_interval=25,num_envs=2,total_steps=50]"
    assert (
        len(list(run_dir.glob("events.out.tfevents.*"))) == 1
    )  # the first run's events were replaced
    with pytest.raises(SystemExit) as refused:  # one line, no traceback, exit status 2
        train_py(*args, "exists=error", cwd=tmp_path)
    assert refused.value.code == 2
    assert capsys.readouterr().err.startswith(f"error: run directory {run_dir} already holds a run")


def test_bad_value_fails_before_training(tmp_path, train_py, capsys):
    with pytest.raises(SystemExit) as refused:
        train_py("algo.alpha=2", cwd=tmp_path)
    assert refused.value.code == 2
    assert capsys.readouterr().err == "error: algo.alpha=2.0 is not allowed; it must be in (0, 1]\n"
    # Hydra made the run directory; nothing of a run was written into it.
    assert not list(tmp_path.rglob("summary.json")) and not list(tmp_path.rglob("events.*"))
    assert not list(tmp_path.rglob("qtable.pt"))


def test_ctrl_c_keeps_finished_work(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable,
        "train.py",
        "robots=2",
        "num_envs=4",
        "total_steps=10000000",
        "log_interval=100",
        "progress=false",
        f"hydra.run.dir={run_dir}",
    ]
    # A shell's background job inherits SIGINT ignored, and Python then installs no handler;
    # restore the default so that this test also works under `pytest &`.
    restore = lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)  # noqa: E731
    proc = subprocess.Popen(cmd, cwd=ROOT, preexec_fn=restore, stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not list(run_dir.glob("events.out.tfevents.*")) and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] and not summary["completed"] and summary["steps"] > 0
    # the end-of-run block (issue 14), also in train.log
    assert out.startswith(f"run:       {run_dir}   (interrupted, {summary['steps']} of 10000000")
    assert out in (run_dir / "train.log").read_text()
    assert (run_dir / "qtable.pt").exists()
    assert not list(run_dir.glob(".*.tmp"))  # nothing half-written


@pytest.mark.parametrize("algo", ["dcm", "iql"])
def test_two_robots_learn_to_capture(algo):
    """A real learning check: captures per 1000 steps rise well above the first window."""
    cfg = config(
        f"algo={algo}",
        "robots=2",
        "num_envs=16",
        "total_steps=2000",
        "log_interval=500",
        "eval_interval=0",
        "seed=1",
    )
    summary = Trainer(cfg).train(run_dir=None)
    curve = summary["history"]["captures_per_1000_steps"]
    assert curve[-1] > 80, curve  # a hand-coded chaser makes about 119
    assert curve[-1] > 1.5 * curve[0], curve


def test_training_is_reproducible():
    cfg = config("robots=2", "num_envs=4", "total_steps=300", "log_interval=100", "eval_interval=0")
    a, b = Trainer(cfg), Trainer(cfg)
    a.train(), b.train()
    assert torch.equal(a.learner.q_table.table, b.learner.q_table.table)


def test_absolute_observation_trains():
    cfg = config(
        "robots=2",
        "num_envs=8",
        "total_steps=200",
        "log_interval=100",
        "eval_steps=20",
        "eval_envs=2",
        "env.observation=absolute",
    )
    trainer = Trainer(cfg)
    trainer.train()
    assert trainer.learner.q_table.table.shape == (2, 10_001, 4)


def test_every_algorithm_on_every_env_through_train_py(tmp_path, train_py):
    algos, envs = registered("algo"), registered("env")  # every schema the package registers
    sweep = tmp_path / "sweep"
    train_py(
        "-m",
        f"algo={','.join(algos)}",
        f"env={','.join(envs)}",
        "robots=2",
        "num_envs=2",
        "total_steps=30",
        "log_interval=10",
        "eval_steps=20",
        "eval_envs=2",
        "env.max_steps=30",  # the final evaluation plays its episodes to their end: short ones
        "progress=false",
        f"hydra.sweep.dir={sweep}",
    )
    summaries = [json.loads(p.read_text()) for p in sweep.rglob("summary.json")]
    assert {(s["algo"], s["env"]) for s in summaries} == {(a, e) for a in algos for e in envs}
    assert all(s["completed"] and s["history"]["step"] == [10, 20, 30] for s in summaries)


def test_box_pushing_logs_phase_split_dq_and_greedy_evaluation(tmp_path):
    cfg = config(
        "env=box_pushing",
        "robots=2",
        "num_envs=4",
        "total_steps=400",
        "log_interval=100",
        "eval_interval=200",
        "eval_steps=60",
        "eval_envs=2",
    )
    trainer = Trainer(cfg)
    summary = trainer.train(run_dir=tmp_path / "run")
    scalars = read_scalars(tmp_path / "run")
    for tag in [
        "train/search/dq_mean",
        "train/search/dq_abs_mean",
        "train/push/dq_abs_mean",
        "train/search/robot_1/dq_mean",
        "train/tasks_per_1000_steps",
        "eval/tasks_per_1000_steps",
        "eval/reference_tasks_per_1000_steps",
        "eval/shortest_steps",
    ]:
        assert tag in scalars, tag
    assert summary["eval_history"]["step"] == [200, 400]
    # The evaluation env uses the training env's box, with a random stream of its own.
    assert trainer.evaluator.env.box_home() == trainer.env.box_home()
    reference = trainer.reference_evaluation()
    assert reference["reference_steps_to_finish"] == reference["shortest_steps"]


def test_exploration_schedule_is_applied_by_the_trainer():
    cfg = config(
        "robots=2",
        "num_envs=2",
        "total_steps=100",
        "log_interval=50",
        "eval_interval=0",
        "algo.exploration=epsilon_greedy",
        "algo.epsilon=1.0",
        "algo.epsilon_final=0.0",
        "algo.anneal_steps=50",
    )
    trainer = Trainer(cfg)
    trainer.train()
    assert trainer.learner.policy.epsilon == 0.0


def test_a_diverging_update_is_reported(recwarn):
    """VDN with a step of alpha per robot entry is unstable for n alpha >= 2 (docs/theory.md)."""
    cfg = config(
        "algo=vdn",
        "algo.step=per_robot",
        "robots=8",
        "num_envs=8",
        "total_steps=500",
        "log_interval=250",
        "eval_interval=0",
        "on_divergence=continue",
    )
    summary = Trainer(cfg).train()
    assert summary["diverged_at"] == 250  # not finite at the first check already
    assert any("diverged" in str(w.message) for w in recwarn)
    stable = Trainer(  # runs 4 times as long as the divergence above took
        config(
            "algo=vdn",
            "robots=8",
            "num_envs=8",
            "total_steps=1000",
            "log_interval=500",
            "eval_interval=0",
        )
    ).train()
    assert stable["diverged_at"] is None


def test_summary_final_is_the_mean_of_the_curves_last_tenth():
    """summary["final"]: the training curve's last 10 % (stats.final_value), the last evaluation."""
    from dcm_torchrl.stats import curve_tail, final_value

    trainer = Trainer(
        config("robots=2", "num_envs=4", "total_steps=2000", "log_interval=100", "eval_steps=50")
    )
    summary = trainer.train()
    curve = summary["history"]["captures_per_1000_steps"]
    assert len(curve) == 20 and curve_tail(curve) == curve[-2:]
    final = summary["final"]
    assert final["captures_per_1000_steps"] == final_value(curve) == sum(curve[-2:]) / 2
    evals = summary["eval_history"]
    assert (
        evals["step"] == [2000]
        and final["eval/captures_per_1000_steps"] == (evals["captures_per_1000_steps"][-1])
    )


def test_a_diverged_run_stops_with_its_files_and_exit_status_3(tmp_path, train_py, capsys):
    """Issue 12, item 9: by default (on_divergence=stop) a run whose Q is no longer finite ends
    at that logging window: summary written (diverged_at, not completed), one line, status 3."""
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as stop:
        train_py(
            "algo=vdn", "algo.step=per_robot", "robots=8", "num_envs=8", "total_steps=5000",
            "log_interval=250", "eval_interval=0", "progress=false", f"hydra.run.dir={run_dir}",
        )  # fmt: skip
    assert stop.value.code == 3
    printed = capsys.readouterr()
    assert "diverged at step 250 of 5000" in printed.err
    assert f"{run_dir}   (diverged at step 250, 250 of 5000 steps, " in printed.out  # issue 14
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["diverged_at"] == 250 and summary["steps"] == 250
    assert not summary["completed"] and not summary["interrupted"]


def test_a_diverged_job_does_not_end_its_sweep(tmp_path, train_py, capsys):
    """In a ``-m`` sweep a diverged job is one result: its files and its line are written, and
    the jobs after it run (a signal still ends the sweep)."""
    train_py(
        "-m", "algo=vdn", "algo.step=per_robot", "robots=8,2", "num_envs=8", "total_steps=500",
        "log_interval=250", "eval_interval=0", "progress=false", f"hydra.sweep.dir={tmp_path}",
    )  # fmt: skip
    assert "diverged at step 250 of 500" in capsys.readouterr().err
    summaries = {
        next(part for part in p.parts if part.startswith("robots_")): json.loads(p.read_text())
        for p in tmp_path.glob("**/summary.json")
    }
    assert summaries["robots_8"]["diverged_at"] == 250 and not summaries["robots_8"]["completed"]
    assert summaries["robots_2"]["completed"] and summaries["robots_2"]["diverged_at"] is None
