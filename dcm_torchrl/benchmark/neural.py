"""The neural training step of ``scripts/bench.py`` (``--neural``): ``q=mlp``, and where its time goes.

What is timed is ``Trainer.train_step()`` of a real :class:`~dcm_torchrl.trainer.Trainer` built
from ``TrainConfig(q=MLPQConfig(), ...)``, the step of ``python train.py q=mlp num_envs=B
robots=n eval_interval=0``: observe, the network's action values, Boltzmann sampling, the env
step, :meth:`NeuralLearner.step <dcm_torchrl.learners.NeuralLearner.step>` (the transition into
the replay buffer, then ``updates_per_step`` Adam steps on sampled minibatches, each with its
soft target update), the metrics and the partial reset. The replay buffer is filled past
``learning_starts`` first (untimed), so every timed step takes its gradient steps.

The total is timed by :func:`~dcm_torchrl.benchmark.harness.measure`, like every other row.
Then :func:`time_parts` runs more steps of the same trainer with a timer around each real call
of the step (each wrapped on its instance for that pass only, and ``Tensor.backward``), and
reports each call's own time per joint step (nested timed calls are subtracted from the one
around them); ``other`` is the rest of the step (the ``Transition`` -> ``TensorDict`` of the
learner, Python glue). On CUDA each timed call is synchronised, so the parts add up to the
total but lose their overlap.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable

import torch

from dcm_torchrl.benchmark import NEURAL
from dcm_torchrl.benchmark.harness import (
    measure,
    peak_memory_mb,
    record,
    reset_peak,
    train_config,
)
from dcm_torchrl.config import ENV_CONFIGS, MLPQConfig, TrainConfig
from dcm_torchrl.trainer import Trainer

#: The env the neural step is timed on.
NEURAL_ENV = "moving_target"
#: The configurations of the neural step: label -> overrides of the env's config dataclass,
#: each timed with the default ``MLPQConfig()``. The one place to change what the network
#: reads: the label picks it on the command line (``--neural-obs``).
NEURAL_ENV_OPTIONS: dict[str, dict] = {
    "index": {"encoding": "index"},  # the local state index, one-hot over its S states
    "features": {"encoding": "features"},  # the local state as a few float features
}

#: The timed calls, in the order of a step: (part, owner, attribute). ``owner`` names an
#: object of the trainer (see :func:`_owners`); the same part may wrap several calls.
PARTS: tuple[tuple[str, str, str], ...] = (
    ("observe", "env", "observation"),
    ("action forward", "learner", "action_values"),
    ("action sample", "policy", "sample"),
    ("env step", "env", "step_tensors"),
    ("buffer extend", "buffer", "extend"),
    ("buffer sample", "buffer", "sample"),
    ("loss forward", "loss", "forward"),
    ("loss backward", "tensor", "backward"),
    ("optimizer step", "optimizer", "zero_grad"),
    ("optimizer step", "optimizer", "step"),
    ("soft update", "target_updater", "step"),
    ("metrics", "env", "phase_of"),
    ("metrics", "metrics", "record"),
    ("env reset", "env", "reset_finished"),
)
#: The rest of a step: what is not inside a timed call.
OTHER = "other"


def part_names() -> list[str]:
    """The parts of the breakdown in the order of a step, then ``other``."""
    return list(dict.fromkeys(p for p, _, _ in PARTS)) + [OTHER]


def neural_train_config(
    B: int, n: int, device, env_options: dict | None = None, q: MLPQConfig | None = None
) -> TrainConfig:
    """``python train.py q=mlp num_envs=B robots=n eval_interval=0`` (DCM, uniform ``f``,
    Boltzmann at T = 1, the default MLP), on :data:`NEURAL_ENV` with ``env_options``."""
    return dataclasses.replace(
        train_config(NEURAL_ENV, B, n, device),
        env=ENV_CONFIGS[NEURAL_ENV](**(env_options or {})),
        q=MLPQConfig() if q is None else q,
    )


def fill_buffer(trainer: Trainer) -> int:
    """Steps ``trainer`` (untimed) until its replay buffer holds ``learning_starts``
    transitions, so that the next step takes gradient steps; returns the steps taken."""
    learner = trainer.learner
    steps = 0
    while len(learner.buffer) < learner.learning_starts:
        trainer.train_step()
        steps += 1
    return steps


def _owners(trainer: Trainer) -> dict[str, object]:
    learner = trainer.learner
    return {
        "env": trainer.env,
        "learner": learner,
        "policy": learner.policy,
        "buffer": learner.buffer,
        "loss": learner.loss,
        "tensor": torch.Tensor,
        "optimizer": learner.optimizer,
        "target_updater": learner.target_updater,
        "metrics": trainer.metrics,
    }


@contextlib.contextmanager
def timed_calls(trainer: Trainer, sync: Callable[[], None]):
    """Wraps every call of :data:`PARTS` in ``trainer`` with a timer, for the ``with`` block.

    Yields ``{part: [seconds, calls]}``; a part's seconds are its own (the time of timed
    calls inside it goes to theirs). Instances get the wrapper as an attribute that shadows
    their method, removed afterwards; ``Tensor.backward`` is patched on the class and restored.
    """
    totals: dict[str, list] = {p: [0.0, 0] for p in part_names() if p != OTHER}
    stack: list[list[float]] = []  # per open timed call: [time spent in timed calls inside]
    owners = _owners(trainer)
    patched = []

    def wrap(part: str, fn):
        def timed(*args, **kwargs):
            sync()
            stack.append([0.0])
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                sync()
                elapsed = time.perf_counter() - t0
                (inner,) = stack.pop()
                totals[part][0] += elapsed - inner
                totals[part][1] += 1
                if stack:
                    stack[-1][0] += elapsed

        return timed

    try:
        for part, owner_name, attr in PARTS:
            owner = owners[owner_name]
            original = vars(owner).get(attr, _MISSING)  # the instance's own (Tensor: the class's)
            # object's setattr: modules and envs treat their attributes specially; a function
            # is no parameter, submodule or spec.
            _set(owner, attr, wrap(part, getattr(owner, attr)))
            patched.append((owner, attr, original))
        yield totals
    finally:
        for owner, attr, original in reversed(patched):
            if original is _MISSING:
                object.__delattr__(owner, attr)  # the class's method shows through again
            else:
                _set(owner, attr, original)


_MISSING = object()


def _set(owner, attr: str, value) -> None:
    if isinstance(owner, type):
        setattr(owner, attr, value)
    else:
        object.__setattr__(owner, attr, value)


def time_parts(trainer: Trainer, steps: int, device: torch.device) -> dict:
    """Times ``steps`` more ``train_step()`` calls with :func:`timed_calls`.

    Returns ``{"steps": steps, "total_s": seconds per step of this instrumented pass,
    "parts": [{"part", "s_per_step", "calls_per_step", "share"}, ...]}`` in the order of
    :func:`part_names` (a list: ``bench.json`` sorts the keys of dicts), ``other`` included (its
    calls are 0); the shares are of ``total_s`` and add up to 1.
    """
    cuda = device.type == "cuda"

    def sync():
        if cuda:
            torch.cuda.synchronize(device)

    with timed_calls(trainer, sync) as totals:
        sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        sync()
        total = time.perf_counter() - t0
    timed = sum(s for s, _ in totals.values())
    totals[OTHER] = [total - timed, 0]
    parts = [
        {"part": p, "s_per_step": s / steps, "calls_per_step": c / steps, "share": s / total}
        for p, (s, c) in totals.items()
    ]
    return {"steps": steps, "total_s": total / steps, "parts": parts}


def part(breakdown: dict, name: str) -> dict:
    """The entry of part ``name`` in a :func:`time_parts` breakdown."""
    (entry,) = [p for p in breakdown["parts"] if p["part"] == name]
    return entry


def bench_neural(label: str, B: int, n: int, args, device, results: list) -> dict:
    """One row of impl ``neural``: the timed ``train_step`` of ``q=mlp`` on :data:`NEURAL_ENV`
    with the options :data:`NEURAL_ENV_OPTIONS` ``[label]``, and its breakdown."""
    options = NEURAL_ENV_OPTIONS[label]
    cfg = neural_train_config(B, n, device, options)
    reset_peak(device)
    trainer = Trainer(cfg)
    filled = fill_buffer(trainer)
    m = measure(
        lambda i: trainer.train_step(), seconds=args.seconds, repeats=args.repeats, device=device
    )
    row = record(results, NEURAL, NEURAL_ENV, "train", B, n, m, peak_memory_mb(device))
    breakdown = time_parts(trainer, max(m["iters"], 1), device)
    row.update(
        variant=label,
        env_options=dict(options),
        q=dataclasses.asdict(cfg.q),
        fill_steps=filled,
        buffer_len=len(trainer.learner.buffer),
        learning_starts=trainer.learner.learning_starts,
        grad_steps_per_step=part(breakdown, "loss backward")["calls_per_step"],
        breakdown=breakdown,
    )
    parts = ", ".join(f"{p['part']} {1e3 * p['s_per_step']:.2f}" for p in breakdown["parts"])
    print(
        f"  {'':<10} obs={label}, ms/step: {parts} (sum {1e3 * breakdown['total_s']:.2f}, "
        f"timed {1e3 * m['per_iter_s']:.2f})",
        flush=True,
    )
    return row
