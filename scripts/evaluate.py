"""Evaluate a trained run: ``python scripts/evaluate.py run=<run dir> [policy=sample] ...``.

A thin wrapper of :mod:`dcm_torchrl.evaluate` (also installed as ``dcm-evaluate``); see
docs/evaluation.md.
"""

from __future__ import annotations

import sys

from dcm_torchrl.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
