"""Refactors change no number: short trainings of every algorithm give the recorded tables.

``tests/data/fingerprints.json`` holds, for each configuration below, a SHA-256 of the final Q
tables (their bytes) and of the learning and evaluation curves (performance timings left out).
They were recorded at commit 60385cf, before the structural refactor of issue 10; the evaluation
digests alone were recorded again for issue 13 (every evaluation starts from the same clocks,
plays out the episodes of its window and also samples the exploration policy), with every table
and curve digest unchanged. They must not change unless the numbers are meant to: then rerun ``python tests/test_fingerprints.py --record``
and say why in the commit. ``compile=true`` is held to the eager numbers by ``test_compile.py``.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data" / "fingerprints.json"
COMMON = ["progress=false", "log_interval=50", "eval_interval=100", "eval_steps=50"]
# DCM on the moving target: the paper's settings (preset=paper), as recorded before issue 13 made
# a step-size and temperature decay its default ("dcm_default", recorded then).
PAPER = "preset=paper"
CASES = {
    "dcm": ["robots=3", "num_envs=8", "total_steps=200", PAPER],
    "dcm_default": ["robots=3", "num_envs=8", "total_steps=200"],
    "iql": ["robots=3", "num_envs=8", "total_steps=200", "algo=iql"],
    "vdn": ["robots=3", "num_envs=8", "total_steps=200", "algo=vdn"],
    "hysteretic": ["robots=3", "num_envs=8", "total_steps=200", "algo=hysteretic"],
    "dcm_self_excluded": [
        "robots=4",
        "num_envs=4",
        "total_steps=200",
        "algo.waiting=excluded",
        "algo.correlation=self",
        PAPER,
    ],
    "dcm_neighbors_learn": [
        "robots=3",
        "num_envs=4",
        "total_steps=200",
        "algo.correlation=neighbors",
        "algo.waiting=learn",
        PAPER,
    ],
    "box_dcm_preset": ["env=box_pushing", "num_envs=8", "total_steps=200"],
    "box_vdn": ["env=box_pushing", "num_envs=8", "total_steps=200", "algo=vdn"],
    "box_reference": ["env=box_pushing", "num_envs=8", "total_steps=200", "algo=reference"],
    "runs_beta": ["robots=2", "num_envs=1", "runs=3", "total_steps=200", "algo.beta=0.2", PAPER],
    "runs_epsilon": [
        "robots=2",
        "num_envs=4",
        "runs=2",
        "total_steps=200",
        "algo.exploration=epsilon_greedy",
        "algo.epsilon_final=0.01",
        "algo.anneal_steps=150",
        "algo.alpha_final=null",  # the paper's constant alpha (no preset: it would reset epsilon)
    ],
}


def _digest(obj) -> str:
    return hashlib.sha256(obj).hexdigest()[:16]


def fingerprint(trainer) -> dict[str, str]:
    """Hashes of what a training produced: the tables, the curves, the evaluations."""

    def curves(histories):
        clean = [
            {
                k: [None if isinstance(v, float) and math.isnan(v) else v for v in vs]
                for k, vs in h.items()
                if "per_second" not in k
            }
            for h in histories
        ]
        return json.dumps(clean, sort_keys=True).encode()

    table = trainer.learner.q_table.table.detach().contiguous()
    return {
        "table": _digest(table.numpy().tobytes()),
        "history": _digest(curves(trainer.histories)),
        "eval": _digest(curves(trainer.eval_histories)),
    }


def train(overrides):
    from helpers import config

    from dcm_torchrl.trainer import Trainer

    trainer = Trainer(config(*COMMON, *overrides))
    trainer.train()
    return trainer


@pytest.mark.parametrize("name", sorted(CASES))
def test_training_gives_the_recorded_numbers(name):
    recorded = json.loads(DATA.read_text())[name]
    assert fingerprint(train(CASES[name])) == recorded


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    DATA.write_text(
        json.dumps({k: fingerprint(train(v)) for k, v in CASES.items()}, indent=2) + "\n"
    )
    print(f"wrote {DATA}")
