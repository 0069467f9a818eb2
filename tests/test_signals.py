"""Issue 12, items 3, 4, 8 and 10 through real processes: a run stopped by a signal writes its
files and a checkpoint and says so in one line; ``train.py resume=<dir>`` continues it bit for
bit, also after SIGKILL; a second training into the same directory is refused; a refused
command leaves the run it refused to touch as it was, ``.hydra/`` included."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from helpers import ROOT, config

from dcm_torchrl.rundir import locked_run_dir
from dcm_torchrl.trainer import Trainer


def _started(run_dir, process, timeout=120.0):
    """Waits until the subprocess trains (its events file exists) and a little more."""
    deadline = time.monotonic() + timeout
    while not any(run_dir.glob("events.out.tfevents.*")):
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "training did not start"
        time.sleep(0.2)
    time.sleep(1.0)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_the_run_with_its_files_written_and_one_line(tmp_path, signum):
    """A real ``python train.py`` and a real signal (twice: the second arrives while the first
    is being handled and changes nothing): exit status 128 + signum, one line on stderr, no
    traceback, and a complete ``summary.json`` marked interrupted."""
    from test_tensorboard import session_events

    run_dir = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "total_steps=3000000", "log_interval=100",
         "eval_interval=0", "progress=false", f"hydra.run.dir={run_dir}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        _started(run_dir, process)
        process.send_signal(signum)
        time.sleep(0.01)
        if process.poll() is None:
            process.send_signal(signum)
        _, err = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 128 + signum, err
    assert "Traceback" not in err
    name = signal.Signals(signum).name
    (line,) = [x for x in err.splitlines() if x.startswith("interrupted")]
    assert line.startswith("interrupted at step ") and f"({name}); resume with: " in line
    assert line.endswith(f"python train.py resume={run_dir}")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] and 0 < summary["steps"] < 3_000_000
    assert (run_dir / "qtable.pt").stat().st_size > 0
    assert session_events(run_dir) == ["start"]  # HPARAMS: open, to be ended by the resume


def test_a_second_writer_of_a_run_directory_is_refused(tmp_path):
    """The lock is the kernel's (``flock``): held here, a training into the same directory
    stops at once with a message naming the holder, and writes nothing there."""
    run_dir = tmp_path / "run"
    with locked_run_dir(run_dir):
        trainer = Trainer(config("robots=2", "total_steps=20", "log_interval=10", "progress=false"))
        with pytest.raises(
            RuntimeError, match=rf"is being written by another training \(pid {os.getpid()}\)"
        ):
            trainer.train(run_dir)
        assert not (run_dir / "summary.json").exists() and not (run_dir / "config.yaml").exists()
    trainer = Trainer(config("robots=2", "total_steps=20", "log_interval=10", "progress=false"))
    assert trainer.train(run_dir)["completed"]  # released: the directory can be written again


# env.max_steps=50: an evaluation plays the episodes it started to their end; short ones.
RUN = ("robots=2", "num_envs=4", "total_steps=800", "log_interval=50", "eval_interval=250",
       "eval_steps=50", "env.max_steps=50", "checkpoint_interval=150", "progress=false")  # fmt: skip


def _files(run_dir) -> dict:
    """The run directory's files, but the lock's holder and Hydra's (empty) log."""
    return {p: p.read_bytes() for p in run_dir.rglob("*")
            if p.is_file() and p.name not in (".lock", "train.log")}  # fmt: skip


def _train_py(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def _stop_after_checkpoint(run_dir, process, signum, checkpoints=1, timeout=120.0):
    """Sends ``signum`` once the run has written ``checkpoints`` periodic checkpoints."""
    deadline = time.monotonic() + timeout
    while len(list((run_dir / "checkpoints").glob("step_*.pt"))) < checkpoints:
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no checkpoint written"
        time.sleep(0.05)
    process.send_signal(signum)
    return process.communicate(timeout=120)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGKILL])
def test_train_py_resume_continues_a_stopped_run_bit_for_bit(tmp_path, signum):
    """SIGTERM writes a checkpoint of the step it stops at; SIGKILL writes nothing, and the run
    resumes from its last periodic checkpoint (TensorBoard drops what was logged after it).
    Either way the tables, curves and scalars equal those of the run trained in one go."""
    from test_checkpoints import curves, scalars
    from test_tensorboard import session_events

    run_dir = tmp_path / "run"
    process = _train_py(*RUN, f"hydra.run.dir={run_dir}")
    _, err = _stop_after_checkpoint(run_dir, process, signum, checkpoints=2)
    assert process.returncode == (128 + signum if signum != signal.SIGKILL else -signum), err
    resumed = _train_py(f"resume={run_dir}")
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    assert "Traceback" not in err

    alone = Trainer(config(*RUN))
    alone.train(tmp_path / "alone")
    table = torch.load(run_dir / "qtable.pt", weights_only=True)["table"]
    assert torch.equal(table, alone.learner.q_table.table.detach())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["completed"] and not summary["interrupted"]
    assert curves(summary["history"]) == curves(alone.history)
    assert curves(summary["eval_history"]) == curves(alone.eval_history)
    assert scalars(run_dir) == scalars(tmp_path / "alone")
    assert session_events(run_dir) == ["start", "end:STATUS_SUCCESS"]  # one HPARAMS row


def test_resume_refuses_a_change_and_a_missing_run_in_one_line(tmp_path, train_py, capsys):
    """A real process for the first refusal (one line, no traceback), this process for the
    others (Hydra's main as in a shell, without the seconds of imports)."""
    run_dir = tmp_path / "run"
    Trainer(config(*RUN, "total_steps=100")).train(run_dir)
    before = _files(run_dir)
    process = _train_py(f"resume={run_dir}", "robots=4")
    _, err = process.communicate(timeout=120)
    assert process.returncode == 2 and "Traceback" not in err, err
    assert "error: resume continues a run as it was configured; robots would change it" in err
    for args, message in [
        ((f"resume={tmp_path / 'none'}",), f"error: resume={tmp_path / 'none'}: no such run"),
        ((f"resume={run_dir / 'qtable.pt'}",), "qtable.pt is not a dcm_torchrl checkpoint"),
    ]:
        with pytest.raises(SystemExit) as refused:
            train_py(*args)
        assert refused.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "none").exists()
    assert _files(run_dir) == before


def test_a_refused_command_leaves_the_run_and_its_hydra_record_as_they_were(
    tmp_path, train_py, capsys
):
    """exists=error refuses a directory that holds a run: one line, exit status 2, and nothing
    of the run changes, its .hydra/ record included (train.py writes .hydra/ itself, once the
    directory is the new run's)."""
    run_dir = tmp_path / "run"
    train_py("robots=2", "total_steps=50", "progress=false", f"hydra.run.dir={run_dir}")
    record = (run_dir / ".hydra" / "overrides.yaml").read_text()
    assert "total_steps=50" in record and "robots=2" in record
    before = _files(run_dir)
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:
        train_py("robots=2", "total_steps=60", "progress=false", "exists=error",
                 f"hydra.run.dir={run_dir}")  # fmt: skip
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith(f"error: run directory {run_dir} already holds")
    assert _files(run_dir) == before
