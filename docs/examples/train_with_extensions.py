"""train.py with ``env=rendezvous``, ``algo=team_iql`` and ``algo.correlation=ring`` available:
import the module that registers them, then train.py's main (docs/extending.md)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # extensions.py beside this file

import extensions  # noqa: E402, F401  (registers them)

from dcm_torchrl.train import main  # noqa: E402

if __name__ == "__main__":
    main()
