"""train.py with ``q=dueling`` available: import the network's module, then train.py's main."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # dueling_network.py beside this file

import dueling_network  # noqa: E402, F401  (registers q=dueling)

from dcm_torchrl.train import main  # noqa: E402

if __name__ == "__main__":
    main()
