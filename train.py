"""Train from the repository root: ``python train.py env=moving_target robots=8``.

See ``python train.py --help`` and docs/configuration.md for every option.
"""

from dcm_torchrl.train import main

if __name__ == "__main__":
    main()
