"""The heap setup of a training process (dcm_torchrl.heap): freed tensors stay for the next step."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

GLIBC = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"

# Training steps at B = 16384, n = 8 (several MB of temporaries each); prints whether the
# Trainer set the thresholds and the fewest minor page faults of 6 windows of 5 steps, after
# 10 warm-up steps. The fewest: the heap still grows now and then (a new peak faults its new
# pages once), but a window without growth faults nothing when freed memory is kept.
STEPS = """
import resource, torch
from dcm_torchrl import heap
from dcm_torchrl.benchmark.harness import train_config
from dcm_torchrl.trainer import Trainer
trainer = Trainer(train_config("moving_target", 16384, 8, torch.device("cpu")))
for _ in range(10):
    trainer.train_step()
windows = []
for _ in range(6):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        trainer.train_step()
    windows.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(heap.keep_freed_memory(), min(windows))
"""


def _run(**env) -> tuple[str, int]:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    kept, faults = subprocess.run(
        [sys.executable, "-c", STEPS],
        capture_output=True,
        text=True,
        check=True,
        env={**environ, **env},
    ).stdout.split()
    return kept, int(faults)


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
def test_a_training_step_reuses_the_memory_the_last_one_freed():
    """With glibc's defaults such a step faulted 80-1000 pages back in (docs/performance.md);
    with the Trainer's setting, five steps in a row fault (almost) none."""
    kept, faults = _run()
    assert kept == "True"
    assert faults < 5 * 3


@pytest.mark.skipif(not GLIBC, reason="the thresholds are glibc's")
@pytest.mark.parametrize(
    "setting",
    [
        {"MALLOC_TOP_PAD_": "1048576"},
        {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1048576"},
        {"DCM_TORCHRL_KEEP_HEAP": "0"},  # the package's own off switch
    ],
)
def test_a_users_own_malloc_settings_are_left_alone(setting):
    kept, _ = _run(**setting)
    assert kept == "False"
