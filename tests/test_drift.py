"""``scripts/drift.py``: eager against compiled, step for step, and a difference is found."""

from __future__ import annotations

import pytest
import torch
from helpers import config, load_script

from dcm_torchrl.benchmark.drift import compare_step_for_step
from dcm_torchrl.trainer import Trainer

SMALL = ("env=moving_target", "robots=2", "num_envs=8", "eval_interval=0")


def test_equal_trainers_stay_equal_and_a_difference_is_found_by_the_next_check():
    """Two eager trainers of one config are equal throughout; nudging one Q entry of one of
    them after step 7 shows at the first check, step 10 (checks every 5), and the report counts
    that entry and its size."""
    equal = compare_step_for_step(Trainer(config(*SMALL)), Trainer(config(*SMALL)), 20, 5)
    assert equal["equal_until"] == 20 and equal["first_difference"] is None
    assert equal["equal_at_end"] and equal["differing_entries"] == 0
    assert equal["agent_steps"] == 20 * 8 * 2

    reference, nudged = Trainer(config(*SMALL)), Trainer(config(*SMALL))
    for _ in range(7):
        reference.train_step()
        nudged.train_step()
    with torch.no_grad():
        nudged.learner.q_table.table.view(-1)[-1] += 0.25  # the holding state: never updated
    result = compare_step_for_step(reference, nudged, 20, 5, taken=7)
    assert result["equal_until"] == 0 and result["first_difference"] == 10  # no check before
    assert not result["equal_at_end"]
    assert result["differing_entries"] >= 1 and result["max_abs_difference"] >= 0.25
    assert result["runs_differing"] == 1 and equal["runs_differing"] == 0


def test_an_impossible_count_is_refused_by_name():
    trainer = Trainer(config(*SMALL))
    with pytest.raises(ValueError, match="steps=0"):
        compare_step_for_step(trainer, trainer, 0)
    with pytest.raises(ValueError, match="taken=5"):
        compare_step_for_step(trainer, trainer, 3, taken=5)


def test_the_script_compares_eager_and_compiled_and_writes_its_table(tmp_path, capsys):
    """The command line end to end, on the configuration tests/test_compile.py compiles (so
    that a warm inductor cache serves it): equal for its 30 steps, and the JSON says so."""
    import json

    drift = load_script("drift")
    out = tmp_path / "drift.json"
    overrides = ["env=moving_target", "robots=2", "num_envs=400", "algo=dcm", "preset=paper"]
    drift.main([*overrides, "--steps", "30", "--check-every", "10", "--out", str(out)])
    table = capsys.readouterr().out
    assert "| equal through step | first difference |" in table
    assert "| 400 | 1 | 2 | 30 | 24,000 | 30 | none | 0 of 2,896 | 0 of 1 | 0 |" in table
    saved = json.loads(out.read_text())
    assert saved["equal_at_end"] and saved["first_difference"] is None
    assert saved["overrides"] == overrides and saved["compile_seconds"] > 0
    with pytest.raises(SystemExit):
        drift.main(["robots"])  # not key=value
