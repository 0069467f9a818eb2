import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from helpers import train_py_in_process  # noqa: E402


@pytest.fixture
def train_py(monkeypatch):
    """``train_py(*args, cwd=None)`` runs ``python train.py <args>`` in this process.

    Hydra's own ``@hydra.main`` parses ``sys.argv`` exactly as in a shell (``-m`` sweeps and
    launchers included), without the seconds of imports of a new interpreter. An error is raised
    as itself (``HYDRA_FULL_ERROR=1``) rather than printed. Hydra's global state and the logging
    handlers it installs are put back afterwards.
    """
    return train_py_in_process(monkeypatch)
