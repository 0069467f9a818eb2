"""An algorithm config, as the theory sees it: its ``f``, its linear pieces, its label.

Everything algorithm-specific comes from the registry (:data:`dcm_torchrl.algorithms.ALGORITHMS`,
each entry's :class:`~dcm_torchrl.algorithms.Theory`); nothing here knows an algorithm by name.
"""

from __future__ import annotations

import torch

from dcm_torchrl.algorithms import algorithm
from dcm_torchrl.objectives.linearised import as_correlation


def theory_of(cfg):
    """The registry's :class:`~dcm_torchrl.algorithms.Theory` of an algorithm config."""
    theory = algorithm(cfg.name).theory
    if theory is None:
        raise ValueError(f"algo={cfg.name} has no learning update to analyse")
    return theory


def correlation_of(cfg, n: int, matrix=None, position=None) -> torch.Tensor | None:
    """The ``f [n, n]`` an algorithm config uses (None for VDN, which has no ``f``)."""
    theory = theory_of(cfg)
    if matrix is not None:
        if not theory.custom_matrix:
            raise ValueError(f"matrix= is only used by algo=dcm, got algo={cfg.name}")
        return as_correlation(matrix, n)
    if theory.correlation is None:
        return None
    return as_correlation(theory.correlation(cfg, n, position))


def linearise(cfg, n: int, f: torch.Tensor | None, terminal: bool = False):
    """``[(piece, rate name, rate, LinearUpdate)]`` of an algorithm config, one per linear piece.

    Hysteresis (``beta``) makes the update piecewise linear: TD errors >= 0 move with alpha,
    negative ones with beta; both pure pieces are returned (a mix of signs is a diagonal ``D``
    between them, see docs/theory.md). ``terminal``: no bootstrapping (``gamma = 0``).
    """
    return theory_of(cfg).pieces(cfg, n, f, 0.0 if terminal else cfg.gamma)


def algo_label(cfg, matrix=None) -> str:
    """A short name for a config, e.g. ``dcm[uniform]``, ``vdn[per_robot]``."""
    label = theory_of(cfg).label(cfg)
    if matrix is not None:  # a user's f replaces the named one
        label = "dcm[custom f]" + label[label.index("]") + 1 :]
    return label
