import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from helpers import train_py_in_process  # noqa: E402


def _share_the_cores_between_workers() -> None:
    """Each pytest-xdist worker gets its share of the cores for torch's threads (and, through
    ``OMP_NUM_THREADS``, for the ``train.py`` processes it starts).

    Why: torch sizes its pool to every core in every worker, so ``-n 2`` on 2 cores runs 4
    spinning OpenMP threads on 2 cores. Small ops then wait on each other: the checkpoint and
    learner tests took 164 s that way and 122 s with one thread per worker. The native kernel
    takes torch's thread count too, so its thread test (``test_native.py``) sets the counts
    it compares itself.
    """
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers <= 1:
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


_share_the_cores_between_workers()


@pytest.fixture
def train_py(monkeypatch):
    """``train_py(*args, cwd=None)`` runs ``python train.py <args>`` in this process.

    Hydra's own ``@hydra.main`` parses ``sys.argv`` exactly as in a shell (``-m`` sweeps and
    launchers included), without the seconds of imports of a new interpreter. An error is raised
    as itself (``HYDRA_FULL_ERROR=1``) rather than printed. Hydra's global state and the logging
    handlers it installs are put back afterwards.
    """
    return train_py_in_process(monkeypatch)
