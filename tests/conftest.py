import logging
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture
def train_py(monkeypatch):
    """``train_py(*args, cwd=None)`` runs ``python train.py <args>`` in this process.

    Hydra's own ``@hydra.main`` parses ``sys.argv`` exactly as in a shell (``-m`` sweeps and
    launchers included), without the seconds of imports of a new interpreter. An error is raised
    as itself (``HYDRA_FULL_ERROR=1``) rather than printed. Hydra's global state and the logging
    handlers it installs are put back afterwards.
    """
    from hydra.core.global_hydra import GlobalHydra

    from dcm_torchrl.train import main

    root = logging.getLogger()

    def run(*args: str, cwd: str | os.PathLike | None = None) -> None:
        monkeypatch.setenv("HYDRA_FULL_ERROR", "1")
        monkeypatch.setattr(sys, "argv", ["train.py", *map(str, args)])
        if cwd is not None:
            monkeypatch.chdir(cwd)
        handlers, level = root.handlers[:], root.level
        try:
            main()
        finally:
            GlobalHydra.instance().clear()
            for handler in root.handlers:
                if handler not in handlers:
                    handler.close()
            root.handlers[:] = handlers
            root.setLevel(level)

    return run
