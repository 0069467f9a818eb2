"""How long the fused step (``compile=true``), or the native one (``native=true``), stays equal
to the eager one, measured.

``tests/test_compile.py`` holds the two equal bit for bit on small cases (60 steps, a few
hundred environments). Inductor's ``exp`` differs from ATen's by one unit in the last place on
about 1 % of inputs, so a Boltzmann draw can flip where the scaled uniform falls inside that
unit (about ``2**-24`` of such draws), and from then on the two runs part. How often that
happens at a real scale is a number, not an argument: :func:`compare_step_for_step` trains
two trainers of one configuration side by side and compares everything they hold (the Q
tables, the env state, the random clocks) every ``check_every`` steps; ``scripts/drift.py``
is its command line. The native step makes every float operation of the eager one in its
order, with the policy's weights computed by torch itself, so it should never part; the same
comparison says whether it does.
"""

from __future__ import annotations

import time

import torch

from dcm_torchrl.benchmark.harness import level_trainer
from dcm_torchrl.trainer import Trainer


def _same(a: Trainer, b: Trainer) -> tuple[bool, int, float, int]:
    """Whether two trainers hold the same numbers: ``(equal, differing Q entries, max |dQ|,
    runs whose tables differ)``."""
    qa, qb = a.learner.q_table.run_tables().detach(), b.learner.q_table.run_tables().detach()
    differing = qa.ne(qb) & ~(qa.isnan() & qb.isnan())  # NaN == NaN here: same bits, same run
    states = all(torch.equal(a.env.state[k], b.env.state[k]) for k in a.env.state)
    clocks = (a.env.rng.counter, a.learner.policy.rng.counter) == (
        b.env.rng.counter,
        b.learner.policy.rng.counter,
    )
    count = int(differing.sum())
    largest = float((qa - qb).abs()[differing].max()) if count else 0.0
    runs = int(differing.flatten(start_dim=1).any(-1).sum())  # [R] -> how many
    return count == 0 and states and clocks, count, largest, runs


def compare_step_for_step(
    reference: Trainer, other: Trainer, steps: int, check_every: int = 100, taken: int = 0
) -> dict:
    """Trains both up to ``steps`` joint steps in lockstep (``taken``: steps both have taken
    already) and compares them every ``check_every`` steps and at the end.

    Returns ``equal_until`` (the last checked step at which everything was equal, before any
    difference), ``first_difference`` (the first checked step at which something differed,
    None if none: the first difference happened in the ``check_every`` steps before it), and,
    at the end, ``equal_at_end``, the Q tables' ``differing_entries`` and
    ``max_abs_difference``, and ``runs_differing``: how many independent runs' tables differ
    (runs do not interact, so a flipped draw parts one run from its twin, not the batch).
    """
    if steps < 1 or check_every < 1 or not 0 <= taken <= steps:
        raise ValueError(
            f"need steps >= 1, check_every >= 1 and 0 <= taken <= steps; got steps={steps}, "
            f"check_every={check_every}, taken={taken}"
        )
    equal_until, first_difference = 0, None
    start = time.perf_counter()
    step = taken
    while True:
        if step % check_every == 0 or step == steps:
            equal, count, largest, runs = _same(reference, other)
            if first_difference is None:
                if equal:
                    equal_until = step
                else:
                    first_difference = step
        if step == steps:
            break
        reference.train_step()
        other.train_step()
        step += 1
    B, n = reference.env.num_envs, reference.env.n_robots
    return {
        "steps": steps,
        "check_every": check_every,
        "envs": B,
        "robots": n,
        "runs": reference.n_runs,
        "agent_steps": steps * B * n,
        "equal_until": equal_until,
        "first_difference": first_difference,
        "equal_at_end": equal,
        "differing_entries": count,
        "table_entries": reference.learner.q_table.table.numel(),
        "runs_differing": runs,
        "max_abs_difference": largest,
        "seconds": time.perf_counter() - start,
    }


#: What :func:`measure_drift` compares the eager step with.
AGAINST = ("compiled", "native")


def measure_drift(cfg, steps: int, check_every: int = 100, against: str = "compiled") -> dict:
    """:func:`compare_step_for_step` of ``cfg`` (a ``TrainConfig``) eager against the same
    configuration with ``compile=true`` (which the config refuses for a network learner) or
    ``native=true`` (``against``); the first step (a compile) is timed apart."""
    if against not in AGAINST:
        raise ValueError(f"against={against!r}: one of {', '.join(AGAINST)}")
    eager = level_trainer(cfg, "train")
    other = level_trainer(cfg, against)
    if other is None:
        raise ValueError(f"{against} does not apply to this configuration (it warned why)")
    start = time.perf_counter()
    other.train_step()  # the compile, if any
    compile_seconds = time.perf_counter() - start
    eager.train_step()
    result = compare_step_for_step(eager, other, steps, check_every, taken=1)
    return {**result, "against": against, "compile_seconds": compile_seconds}
