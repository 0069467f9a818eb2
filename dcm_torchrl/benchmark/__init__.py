"""The throughput benchmark behind ``scripts/bench.py`` (see ``docs/performance.md``).

- :mod:`~dcm_torchrl.benchmark.references`: the moving-target task and DCM-MultiQ written
  plainly, in raw torch and in plain Python, the yardsticks the package is timed against;
- :mod:`~dcm_torchrl.benchmark.harness`: the measurements (warm-up, calibration, medians,
  memory peaks), the timed levels of the package and the references, their ratios;
- :mod:`~dcm_torchrl.benchmark.neural`: the neural training step (``q=mlp``) and where its
  time goes;
- :mod:`~dcm_torchrl.benchmark.report`: the markdown tables and the machine line.

The names below are the vocabulary that the harness writes into each result row and the report
reads back. Importing this package imports neither the trainer nor TorchRL: the references stay
usable on their own.
"""

from __future__ import annotations

#: The levels of the package that are timed, each containing the previous one: ``env``
#: (step + partial reset with random actions), ``act`` (+ Q lookup and Boltzmann sampling),
#: ``train`` (``Trainer.train_step()``: + the tabular update and the metrics).
LEVELS = ("env", "act", "train")
#: The level of ``train`` fused by ``torch.compile`` (``--compile``); the references have no
#: such level, so it is compared with their ``train``.
COMPILED = "compiled"
#: The level of ``train`` on the hand-written C++ step (``--native``, ``native=true``), also
#: compared with the references' ``train``.
NATIVE = "native"
#: The levels that do ``train``'s work another way.
TRAIN_LEVELS = ("train", COMPILED, NATIVE)
#: The impl of the neural training step (``--neural``): ``Trainer.train_step()`` with
#: ``q=mlp`` at level ``train`` (see :mod:`~dcm_torchrl.benchmark.neural`).
NEURAL = "neural"

__all__ = ["COMPILED", "LEVELS", "NATIVE", "NEURAL", "TRAIN_LEVELS"]
