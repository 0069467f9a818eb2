"""Issue 12, items 3 and 4: a run stopped by a signal writes its files and says so in one line;
a second training into the same directory is refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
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
    assert line.startswith(f"interrupted by {name} at step ") and str(run_dir) in line
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] and 0 < summary["steps"] < 3_000_000
    assert (run_dir / "qtable.pt").stat().st_size > 0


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
